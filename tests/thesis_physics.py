"""The thesis's own tissue physics as scenario overrides, shared by the tests that check published
thesis figures or the lockstep machinery on it (conventions, "Tissue physics"): springs tied to the
tip's path and the full bevel force from entry. The scenarios' default is the tip_heading rule with
the bevel force building up; their ``tissue.tip_force_N`` is calibrated for that default, so tests
of thesis figures also set the thesis's force (``tissue.models_tip_force_N`` where a file keeps it)."""

THESIS_PHYSICS = {"tissue.path_rule": "tip_position", "needle.bevel_length_mm": 0.0}
