"""Run results: the :class:`RunResult` container, shape metrics, and writing a result directory.

``result.json`` layout (keys other scripts rely on):

* ``scenario``, ``engine``, ``reference`` (thesis table/figure), ``scenario_settings`` (every key);
* ``series``: equal-length lists, at least ``depth_mm``, ``tip_mm``, ``lateral_force_N``,
  ``bevel_sign`` (the steering plane ``y``); experiments add their own (``estimate_tip_mm``, ...),
  3D insertions the ``x`` axis (``tip_x_mm``, ``tip_y_mm``; :mod:`needlesim.experiments.insertion`);
* ``final_shape``: ``z_mm`` (from the clamp, see :mod:`needlesim.conventions`) and ``u_mm`` (``y``;
  3D insertions on the model engine add ``x_mm``);
* ``metrics``: ``tip_final_mm``, ``max_abs_shape_mm``, ``area_mm2`` and experiment metrics;
* ``comparison``: rows ``{quantity, published, ours, difference, role, low, high, source, agrees}``
  (:mod:`needlesim.agreement`), one per number in the
  scenario's ``[published]`` table, matched to ``metrics`` by key (:func:`build_comparison`);
* ``warnings``: one line per reason to doubt the numbers (a model outside its domain of validity,
  a MuJoCo warning during the run; :func:`needlesim.runner.run`), empty when there is none.

A result directory is written to a temporary sibling and renamed into place only when complete,
so an interrupted or failed run never leaves a directory that looks finished. It holds a marker,
``.needlesim-result``, listing every file the run wrote; an existing ``out_dir`` is replaced only
when it is such a directory holding nothing else (:func:`check_out_dir`), and never while another
run holds it (:func:`claim_out_dir`). Anything else is refused with :class:`OutputError`.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import math
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class RunResult:
    """What one run produced; ``series``, ``final_shape`` and ``metrics`` match ``result.json``."""

    scenario: str
    engine: str
    reference: str = ""
    series: dict[str, list] = field(default_factory=dict)
    final_shape: dict[str, list] = field(default_factory=dict)
    metrics: dict[str, object] = field(default_factory=dict)
    comparison: list[dict] = field(default_factory=list)
    settings: dict = field(default_factory=dict)
    extra_series: dict[str, dict[str, list]] = field(default_factory=dict)
    """Further named curves that do not share the main depth axis (e.g. the fit-run of Chapter 4)."""
    warnings: list[str] = field(default_factory=list)
    """Why the numbers may not be trusted (``result.json`` ``warnings``); empty when there is no reason."""

    def to_json(self) -> dict:
        return _plain(
            {
                "scenario": self.scenario,
                "engine": self.engine,
                "reference": self.reference,
                "series": self.series,
                "final_shape": self.final_shape,
                "metrics": self.metrics,
                "comparison": self.comparison,
                "extra_series": self.extra_series,
                "warnings": self.warnings,
                "scenario_settings": self.settings,
            }
        )


def _plain(value):
    """JSON-safe copy: numpy to Python, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def flatten(table: dict, prefix: str = "") -> dict[str, object]:
    """``{"tip_mm_at": {"60": 1.0}}`` -> ``{"tip_mm_at.60": 1.0}``."""
    flat = {}
    for key, value in table.items():
        if isinstance(value, dict):
            flat.update(flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def build_comparison(published: dict, metrics: dict, agreement: dict | None = None) -> list[dict]:
    """One row per published number: ``{quantity, published, ours, difference}`` and the
    ``[agreement]`` fields of :func:`needlesim.agreement.judge` (``role``, ``low``, ``high``,
    ``source``, ``agrees``).

    Published values are matched to metrics by their (flattened, dotted) key; a published number
    the run does not reproduce keeps ``ours = None`` so the report still shows it.
    """
    from needlesim.agreement import entries, judge

    judged = entries(agreement or {})
    ours = flatten(metrics)
    rows = []
    for key, value in flatten(published).items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        mine = ours.get(key)
        mine = float(mine) if isinstance(mine, (int, float)) and not isinstance(mine, bool) else None
        rows.append({"quantity": key, "published": float(value), "ours": mine,
                     "difference": None if mine is None else mine - float(value), **judge(judged.get(key), mine)})
    return rows


def shape_metrics(z_mm, u_mm, entry_mm: float) -> dict[str, float]:
    """Metrics of a final needle shape (Table 5.2 style).

    ``max_abs_shape_mm``: max |u| over the inserted part (z >= entry_mm);
    ``area_mm2``: |A_e|, the area between the shape and the straight line over the inserted part,
    integral of |u| dz (trapezoidal rule on the given samples);
    ``tip_final_mm``: u at the last sample (the tip).
    """
    z = np.asarray(z_mm, dtype=float)
    u = np.asarray(u_mm, dtype=float)
    inside = z >= entry_mm - 1e-9
    zi, ui = z[inside], np.abs(u[inside])
    area = float(np.sum(0.5 * (ui[1:] + ui[:-1]) * np.diff(zi))) if zi.size > 1 else 0.0
    return {
        "tip_final_mm": float(u[-1]),
        "max_abs_shape_mm": float(ui.max()) if ui.size else 0.0,
        "area_mm2": area,
    }


MARKER = ".needlesim-result"
"""The file that makes a directory recognisably a needlesim result: JSON, ``{"written_by": ...,
"files": [every file written, relative, "/"-separated]}``."""


class OutputError(ValueError):
    """An output path a run will not write to; the message names the option and the path."""


def _manifest(folder: Path) -> list[str]:
    """Every file and symbolic link under ``folder``, relative, sorted (the marker's ``files``)."""
    found = []
    for root, dirs, files in os.walk(folder):
        for name in files + [d for d in dirs if os.path.islink(os.path.join(root, d))]:
            found.append(Path(root, name).relative_to(folder).as_posix())
    return sorted(found)


def _foreign_entry(folder: Path) -> str | None:
    """The first entry of ``folder`` that its marker does not list (``MARKER`` itself if it is
    missing or unreadable), or None when the folder is a needlesim result and nothing else."""
    try:
        files = json.loads((folder / MARKER).read_text(encoding="utf-8"))["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return MARKER
    if not isinstance(files, list) or not all(isinstance(name, str) and name for name in files):
        return MARKER  # not a marker needlesim wrote (its "files" is a list of relative paths)
    listed = set(files)
    parents = {part for name in listed for part in map(str, Path(name).parents)}
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            entry = Path(root, name).relative_to(folder).as_posix()
            if entry != MARKER and entry not in listed and (name in files or entry not in parents):
                return entry
    return None


def check_out_dir(out_dir: str | Path, key: str = "out_dir") -> Path:
    """``out_dir`` resolved, if a run may write its result directory there; else :class:`OutputError`
    (its message starts with ``key``, e.g. ``--out``).

    Allowed: a path that does not exist yet, whose nearest existing ancestor is a writable
    directory, or a previous needlesim result directory (:data:`MARKER`) holding only what that run
    wrote. Refused: an existing file, a symbolic link, any other directory (the current directory or
    one above it included), a path under a file or in a read-only directory.
    """
    given = Path(out_dir)
    out = given.resolve()
    where = f"{key} {given}"
    if given.is_symlink():
        raise OutputError(f"{where} is a symbolic link; give a new directory path")
    cwd = Path.cwd().resolve()
    if out == cwd or out in cwd.parents:
        raise OutputError(f"{where} is the current directory or one above it; give a new directory path")
    if out.exists():
        if not out.is_dir():
            raise OutputError(f"{where} is an existing file; give a new directory path")
        foreign = _foreign_entry(out)
        if foreign == MARKER:
            raise OutputError(f"{where} exists and is not a needlesim result directory (it has no {MARKER}); "
                              "needlesim replaces only its own results: give a new path, or remove it yourself")
        if foreign is not None:
            raise OutputError(f"{where} holds {foreign!r}, which needlesim did not write; "
                              "move it away or give a new path")
    ancestor = out.parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise OutputError(f"{where}: {ancestor} is a file, not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise OutputError(f"{where}: cannot write in {ancestor} (permission denied)")
    return out


_HELD: dict[Path, int] = {}
"""Output directories this process has claimed: their lock file descriptors."""

PROCESS_TOKEN = uuid.uuid4().hex
"""This process's token, in the name of every staging directory it makes beside an output
directory (``.<name>.needlesim-partial-<token>-...``, ``.<name>.needlesim-replaced-<token>-...``):
a run removes only siblings carrying its own token, never a folder of the user's."""

LOCK_TEXT = "needlesim lock: the run holding this file writes the directory beside it\n"
"""The content of a lock file (:func:`claim_out_dir`): a file of that name without it is the user's."""

_NAME_BYTES = 100  # an output name longer than this is shortened in its siblings' names (limit 255)


def sibling(out: Path, kind: str) -> Path:
    """The hidden sibling ``.<name>.needlesim-<kind>`` of ``out`` (a long name shortened, with a hash
    of it, so the sibling's name stays within the file system's 255 bytes)."""
    name = out.name
    if len(name.encode()) > _NAME_BYTES:
        name = name.encode()[:60].decode(errors="ignore") + "-" + hashlib.sha256(out.name.encode()).hexdigest()[:16]
    return out.parent / f".{name}.needlesim-{kind}"


def _take_lock(lock: Path, key: str, out_dir) -> int:
    """The descriptor of ``lock``, created (holding :data:`LOCK_TEXT`) or taken over from a finished
    or killed run, flocked; OutputError while another run holds it or when the file is not a lock."""
    busy = OutputError(f"{key} {out_dir} is being written by another needlesim run; "
                       "wait for it to finish or give another path")
    while True:
        try:
            descriptor = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
            created = True
        except FileExistsError:
            try:
                descriptor = os.open(lock, os.O_RDWR)
            except FileNotFoundError:
                continue  # removed meanwhile by the run that held it: try again
            created = False
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(descriptor)
            raise busy from None
        try:
            same = os.stat(lock).st_ino == os.fstat(descriptor).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # another run removed it and made a new one meanwhile
            os.close(descriptor)
            continue
        if created:
            os.write(descriptor, LOCK_TEXT.encode())
            return descriptor
        content = os.pread(descriptor, len(LOCK_TEXT) + 1, 0).decode(errors="replace")
        if content == LOCK_TEXT:
            return descriptor  # a finished or killed run's lock: ours now
        os.close(descriptor)
        if content == "":  # a run that has just created it and not written it yet
            raise busy
        raise OutputError(f"{key} {out_dir}: {lock} exists and is not a needlesim lock file; move it away "
                          "or give another path")


@contextlib.contextmanager
def _hold(target: Path, key: str, given) -> Iterator[Path]:
    """Hold ``target`` (resolved) with its lock file (:func:`_take_lock`) until the block ends:
    missing parent folders made first, and removed again at the end if ``target`` is not there;
    re-entrant within a process."""
    if target in _HELD:
        yield target
        return
    made = [folder for folder in (target.parent, *target.parent.parents) if not folder.exists()]
    target.parent.mkdir(parents=True, exist_ok=True)
    lock = sibling(target, "lock")
    try:
        descriptor = _take_lock(lock, key, given)
    except BaseException:
        _remove_empty(made)
        raise
    _HELD[target] = descriptor
    try:
        yield target
    finally:
        del _HELD[target]
        with contextlib.suppress(FileNotFoundError):
            os.unlink(lock)
        os.close(descriptor)
        if not target.exists():
            _remove_empty(made)


def claim_file(path: str | Path, key: str = "path"):
    """Hold the file ``path`` (a recording) for this process until the block ends, with a lock file
    beside it as :func:`claim_out_dir`'s: two runs never write the same file (the second stops at
    once with :class:`OutputError`). Its missing parent folders are made (removed again if the file
    is not there at the end)."""
    return _hold(Path(path).resolve(), key, path)


def claim_out_dir(out_dir: str | Path, key: str = "out_dir"):
    """Check ``out_dir`` (:func:`check_out_dir`) and hold it for this process until the block ends,
    so two runs never write the same result directory: while another process holds it,
    :class:`OutputError` at once. The lock is a file beside it, ``.<name>.needlesim-lock`` holding
    :data:`LOCK_TEXT` (a finished or killed run's is taken over; a file of that name that is not a
    lock is refused, never removed), removed at the end. Parent folders made for ``out_dir`` are
    removed again when the block ends without it (a refused or failed run). Re-entrant within a
    process."""
    return _hold(check_out_dir(out_dir, key), key, out_dir)


def _remove_empty(folders: list[Path]) -> None:
    """Remove ``folders`` (made by this run, deepest first) where they are still empty."""
    for folder in folders:
        with contextlib.suppress(OSError):
            folder.rmdir()


def write_result_dir(payload: dict, out_dir: str | Path, json_name: str = "result.json",
                     write_files=None, key: str = "out_dir") -> Path:
    """Write ``payload`` as ``json_name`` into ``out_dir``, atomically; ``write_files``, a callable
    taking the (staging) directory, may add more files (figures, pages).

    Everything is written into a temporary directory beside ``out_dir``, with the :data:`MARKER`
    listing it, which replaces ``out_dir`` only once complete; on any error (or Ctrl-C) the temporary
    directory is removed. ``out_dir`` must pass :func:`check_out_dir` (before and after the writing)
    and is held with :func:`claim_out_dir` meanwhile; ``key`` names it in errors.
    """
    with claim_out_dir(out_dir, key) as out:
        staging = Path(tempfile.mkdtemp(prefix=f"{sibling(out, 'partial').name}-{PROCESS_TOKEN}-", dir=out.parent))
        try:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(staging, 0o777 & ~umask)  # an ordinary directory, not mkdtemp's private 0700
            with open(staging / json_name, "w", encoding="utf-8") as handle:
                json.dump(_plain(payload), handle, indent=1)
            if write_files is not None:
                write_files(staging)
            marker = {"written_by": "needlesim", "files": _manifest(staging)}
            (staging / MARKER).write_text(json.dumps(marker, indent=1), encoding="utf-8")
            check_out_dir(out_dir, key)
            _swap_in(staging, out)
        except BaseException as error:
            shutil.rmtree(staging, ignore_errors=True)
            if isinstance(error, OSError) and error.filename is None:   # a write's error (a full disk)
                raise OSError(error.errno, error.strerror, str(out)) from error   # names no file: name the result
            raise
    return out


def _swap_in(staging: Path, out: Path) -> None:
    """Move ``staging`` to ``out``; a previous result there is moved aside first, then removed."""
    if not out.exists():
        os.rename(staging, out)
        return
    previous = sibling(out, f"replaced-{PROCESS_TOKEN}-{uuid.uuid4().hex}")
    os.rename(out, previous)
    try:
        os.rename(staging, out)
    except BaseException:
        os.rename(previous, out)
        raise
    shutil.rmtree(previous)
