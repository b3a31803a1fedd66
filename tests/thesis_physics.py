"""The thesis's own tissue physics as scenario overrides, shared by the tests that check published
thesis figures or the lockstep machinery on it (conventions, "Tissue physics"): springs tied to the
tip's path, the full bevel force from entry and no cutting offset. The scenarios' default is the
tip_relaxation rule with the bevel force building up (and, on the base-clamped benches, a cutting
offset instead of a tip force); their ``tissue.tip_force_N`` is identified for that default, so tests
of thesis figures also set the thesis's force (``tissue.models_tip_force_N`` where a file keeps it)."""

THESIS_PHYSICS = {"tissue.path_rule": "tip_position", "needle.bevel_length_mm": 0.0, "tissue.cutting_offset_mm": 0.0}
