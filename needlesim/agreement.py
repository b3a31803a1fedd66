"""What a published number is to a scenario, and when ours agrees with it: the ``[agreement]`` table.

A scenario or sweep file's ``[agreement]`` table mirrors its ``[published]`` table: at the path of
a published number, a table ::

    [agreement.model_error_mm_at]
    "140" = { role = "validation", high = 2.22, source = "Table 6.2: |e| + 2 sigma/sqrt(n)" }

* ``role``: ``"calibration"`` where a parameter of the scenario was identified on this number
  (so agreement there shows the identification, not the physics), ``"validation"`` where nothing
  was fitted to it. A published number without an entry is validation.
* ``low``, ``high`` (either or both, in the number's own unit): ours agrees when
  ``low <= ours <= high``: the published uncertainty (Table 6.2's standard errors, ...) or a
  tolerance the file states, with ``source`` saying which. Without them agreement is not judged.

:func:`check_agreement` validates a table against its ``[published]`` table (one line naming the
key); :func:`entries` flattens it to ``{dotted quantity: entry}``, the keys of
:func:`needlesim.results.build_comparison`'s rows, which carry ``role``, ``low``, ``high``,
``source`` and ``agrees`` (True, False, or None where not judged or not produced).
"""

from __future__ import annotations

import math
import numbers

ROLES = ("calibration", "validation")
_ENTRY_KEYS = {"role", "low", "high", "source"}


class AgreementError(ValueError):
    """An ``[agreement]`` table that does not fit its ``[published]`` table; the message names the key."""


def _is_entry(value) -> bool:
    return isinstance(value, dict) and "role" in value


def entries(table: dict, prefix: str = "") -> dict[str, dict]:
    """``{dotted quantity: entry}`` of an ``[agreement]`` table (module docstring)."""
    flat = {}
    for key, value in table.items():
        if _is_entry(value):
            flat[f"{prefix}{key}"] = value
        elif isinstance(value, dict):
            flat.update(entries(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value   # not a table: check_agreement refuses it
    return flat


def _published_numbers(table: dict, prefix: str = "") -> set[str]:
    found = set()
    for key, value in table.items():
        if isinstance(value, dict):
            found |= _published_numbers(value, f"{prefix}{key}.")
        else:
            found.add(f"{prefix}{key}")
    return found


def _bound(where: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise AgreementError(f"{where} must be a number, got {value!r:.60}")
    try:
        number = float(value)
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        raise AgreementError(f"{where} must be a finite number, got {value!r:.60}")
    return number


def check_agreement(table: dict, published: dict, key: str = "agreement") -> None:
    """AgreementError naming the key unless every entry of ``table`` sits at the path of a number
    of ``published`` and has a known ``role``, numeric ``low <= high`` and a text ``source``."""
    known = _published_numbers(published)
    for quantity, entry in entries(table).items():
        where = f"{key}.{quantity}"
        if not isinstance(entry, dict):
            raise AgreementError(f"{where} must be a table {{ role = ..., low = ..., high = ..., source = ... }}, "
                                 f"got {entry!r:.60}")
        if quantity not in known:
            raise AgreementError(f"{where} has no published number at published.{quantity}")
        unknown = sorted(set(entry) - _ENTRY_KEYS)
        if unknown:
            raise AgreementError(f"{where}.{unknown[0]} is not a key of an agreement entry "
                                 f"(known: {', '.join(sorted(_ENTRY_KEYS))})")
        if entry["role"] not in ROLES:
            raise AgreementError(f"{where}.role must be one of {', '.join(map(repr, ROLES))}, got {entry['role']!r:.60}")
        low = _bound(f"{where}.low", entry["low"]) if "low" in entry else -math.inf
        high = _bound(f"{where}.high", entry["high"]) if "high" in entry else math.inf
        if not low <= high:
            raise AgreementError(f"{where}: low must be <= high, got {low} and {high}")
        if not isinstance(entry.get("source", ""), str):
            raise AgreementError(f"{where}.source must be a string, got {entry['source']!r:.60}")


def judge(entry: dict | None, ours: float | None) -> dict:
    """The comparison row's agreement fields for one quantity: ``role``, ``low``, ``high``,
    ``source`` and ``agrees`` (module docstring)."""
    entry = entry or {}
    low, high = entry.get("low"), entry.get("high")
    judged = (low is not None or high is not None) and ours is not None
    agrees = None
    if judged:
        agrees = bool((low is None or ours >= low) and (high is None or ours <= high))
    return {"role": entry.get("role", "validation"), "low": None if low is None else float(low),
            "high": None if high is None else float(high), "source": entry.get("source", ""), "agrees": agrees}
