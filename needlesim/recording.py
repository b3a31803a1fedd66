"""Rerun recordings of a needle insertion: :class:`NeedleRecorder` (plain numpy arrays in, ``.rrd`` out).

The recorder writes a Rerun (``rerun-sdk`` 0.41) recording straight to a file: no viewer, no display,
no network. It knows nothing about the command line; a bench of either engine (:mod:`needlesim.bench`:
the MuJoCo testbed or the energy-model bench) feeds it through :meth:`NeedleRecorder.attach` (during
the run, from the bench's ``on_step`` and ``on_frame`` hooks), then :func:`record_result_series` adds
the lockstep models' curves from the result (:func:`run_recorded` does both).

Frames and units: world coordinates are those of :mod:`needlesim.conventions` in mm (``z`` the
insertion axis, ``y`` the steering plane): the scene's world frame (:mod:`needlesim.scene`) in mm,
the template's tissue-side face at ``z = 0``; on the base-clamped bench, whose clamp moves with the
needle (the tissue is fixed in the world), ``z = 0`` is the clamp's *initial* position. Values in plots carry their unit in the quantity name (``tip_mm``).

Timelines: ``sim_time`` (a duration, seconds of simulated time) and ``depth_um`` (a sequence: the
insertion depth in integer micrometres, because Rerun sequences are integers; 140 mm is 140000).

Entity paths (outside scripts rely on them):

* ``world/needle`` (line strip), ``world/tip_path`` (the path the tip has cut), ``world/models/<name>``
  (a model's shape a caller gives :meth:`NeedleRecorder.log_frame`), ``world/tissue/layer_<i>`` (transparent boxes), ``world/template``
  (or ``world/clamp`` on the base-clamped bench), ``world/guide``, ``world/probe`` (imaging plane),
  ``world/bevel`` and ``world/lateral_force`` (arrows), ``world/axes`` (labelled axes);
  ``world/target`` (a point, the scenario's ``[target]``) and ``world/obstacles/<name>`` (each of its
  ``[[obstacles]]``: a cylinder or a box, where the MuJoCo scene's geom ``obstacle_<name>`` is), static,
  from template coordinates (conventions: world ``z`` = tissue surface + depth);
* ``ultrasound/image`` (the transverse slice: rows along ``x``, columns along ``y``),
  ``ultrasound/detected``, ``ultrasound/true`` (points in image pixels, ``(column, row)`` of the
  centre's ``(x, y)``), ``ultrasound/axes`` (two arrows labelled with the image's axes);
* ``plots/<quantity>/<source>``: scalars, e.g. ``plots/tip_mm/truth``, ``plots/tip_mm/model5``,
  ``plots/tip_error_mm/model5``, ``plots/lateral_force_N/commanded``, ``plots/bevel_sign/commanded``;
  the testbed adds, every physics step, ``plots/base_force_N/measured``,
  ``plots/sensor_moment_Nm/measured`` (``M_R``), ``plots/lateral_force_N/measured`` and
  ``.../setpoint`` (force mode), ``plots/rotation_deg/stage`` (the base angle),
  ``plots/bevel_sign/stage`` (its cosine) and ``plots/bevel_sign/truth`` (the tip's bevel direction, y);
  3D recordings (``three_d``: a scenario with :attr:`~needlesim.scenario.Scenario.three_d_keys`) add the
  tip's second lateral axis, ``plots/tip_x_mm/truth`` (and ``plots/tip_x_mm/ultrasound`` on the
  testbed), with its own plot in the blueprint; ``plots/tip_mm/...`` stays ``y``.

Cost: the 3D scene is logged at most ``scene_rate_hz`` times per simulated second (a call in between
returns at once; the newest skipped frame is written on :meth:`NeedleRecorder.close`, so the final
state is always there; the testbed's skipped frames are not even computed, the newest state is
drawn on close); frames and scalars are buffered and sent as columns. Every write (one time step's
rows, a frame, a flush, closing) is one atomic section of :mod:`needlesim.interrupts`: a stop signal
lands between two of them, never inside, so the buffered columns stay consistent. The tip path keeps the
frames' tips, one per ``tip_path_spacing_mm`` of tip travel at most. :meth:`close` runs in ``__exit__``, so a run interrupted with
Ctrl-C inside ``with NeedleRecorder(...)`` leaves a readable file of what was logged so far.
"""

from __future__ import annotations

import errno
import math
import os
import re
import threading
from functools import partial
from pathlib import Path
from typing import Self

import numpy as np

from needlesim import validation
from needlesim.conventions import MM
from needlesim.interrupts import atomic

TIME = "sim_time"
DEPTH = "depth_um"
PLOT_VIEWS = (("tip_mm",), ("tip_x_mm",), ("tip_error_mm",), ("lateral_force_N",), ("base_force_N",),
              ("base_moment_Nm", "sensor_moment_Nm"), ("bevel_sign",))
"""The blueprint's plots, top to bottom, by the quantities each shows (any other quantity is still
recorded under ``plots/`` and can be added in the viewer); ``tip_x_mm`` only in 3D recordings."""

SIM_SCENE_RATE_HZ = 10.0
"""3D frames per simulated second for a recording of the testbed (``needlesim run --engine sim
--record``): at the 5 mm/s insertion speed a frame per 0.5 mm, the tip path's spacing; the plots
still get every physics step and the ultrasound every frame. It keeps the recorder's cost on a
140 mm insertion near a fifth of the simulation's (benchmarks/bench_recording.py)."""

_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")
_MODEL_COLOURS = ((230, 120, 20), (40, 160, 60), (150, 60, 200), (20, 150, 200), (200, 40, 120),
                  (120, 120, 20))
_NEEDLE_COLOUR = (220, 220, 230)
_LAYER_COLOURS = ((230, 140, 140, 45), (140, 200, 140, 45), (140, 160, 230, 45), (220, 200, 120, 45))
_SCALAR_FLUSH_ROWS = 2048
_FRAME_FLUSH_COUNT = 64
FLUSH_PERIOD_S = 1.0
"""Simulated seconds between flushes of everything buffered to the file, so that a run killed
outright (``kill -9``) leaves a file the Rerun tools read up to its last second."""
FLUSH_TIMEOUT_S = 4.0
"""Longest wait for the recording's writes to reach the file (:meth:`NeedleRecorder.flush`)."""
_OBSTACLE_COLOUR = (237, 227, 199, 180)  # bone, as the scene's OBSTACLE_RGBA
_TARGET_COLOUR = (255, 40, 200)
_TARGET_RADIUS_MM = 1.0
_BEVEL_ARROW_MM = 10.0
_FORCE_ARROW_MM_PER_N = 5.0


def _check_time(method: str, time_s, depth_mm) -> None:
    """ValueError unless ``time_s`` and ``depth_mm`` are finite numbers: a row at a NaN time would make
    Rerun refuse the whole batch of columns it is sent in, valid rows included."""
    if not (math.isfinite(time_s) and math.isfinite(depth_mm)):
        raise ValueError(f"{method}: time_s and depth_mm must be finite numbers, got {time_s!r} and {depth_mm!r}")


RERUN_LOG_LEVEL = "off"
"""Rerun's own log level (its ``RUST_LOG``) unless the environment sets one: a recorder's failures
(a full disk, a file size limit) reach the user as needlesim's one-line errors, so Rerun's native
ERROR and WARN lines about the same failure would only repeat them, in colour, on stderr. Set
here, before this module imports Rerun (its native side reads it when it starts logging)."""
os.environ.setdefault("RUST_LOG", RERUN_LOG_LEVEL)


def _rerun():
    import rerun

    return rerun


_stream_wedged = False
"""Whether a recording of this process could not be closed (its writer stuck on a full disk or a
FIFO): then finished streams are no longer swept (:func:`_sweep_finished_streams`), whose flush
would wait for that writer."""

_blueprint_stream = None
"""The one blueprint stream of this process (:func:`_save_with_blueprint`)."""
_blueprint_lock = threading.Lock()
"""Recorders opened in two threads at once take turns at it (each file's blueprint is logged into
the stream's memory sink of that moment)."""


def _sweep_finished_streams() -> None:
    """Release the Rerun streams of recorders closed and dropped before this one.

    rerun-sdk 0.41 keeps every ``RecordingStream`` alive after it is closed and no longer referenced
    (two native threads and its batched data each) until ``flush_and_cleanup_orphaned_recordings``
    runs, which ``rr.init`` calls for the same reason and a stream made with ``RecordingStream(...)``
    never does (its ``__del__`` calls only ``disconnect_orphaned_recordings``, which leaves them).
    Each new recorder sweeps them, so at most one closed stream lingers (tests/test_recording.py)."""
    if not _stream_wedged:
        from rerun_bindings import rerun_bindings

        rerun_bindings.flush_and_cleanup_orphaned_recordings()


def _save_with_blueprint(stream, path: Path, three_d: bool) -> None:
    """``stream.save(path, default_blueprint=default_blueprint(three_d))``, through one blueprint
    stream per process.

    Rerun's ``save(default_blueprint=...)`` (and ``send_blueprint``) log the blueprint to a new
    in-memory blueprint stream each time, which is never released (its memory sink holds it: two
    native threads and about 1 MB per file, so an env with ``render_mode="rerun"`` grew by 1.2 MB an
    episode even with :func:`_sweep_finished_streams`). Here the same blueprint stream is given a
    fresh memory sink for each file and the blueprint logged to it again, then saved with the file
    as ``save`` does (``rerun.sinks.save``: Rerun's internal bindings, tied to the pinned 0.41 series;
    tests/test_recording.py checks every file's blueprint and the thread count)."""
    global _blueprint_stream
    from rerun_bindings import rerun_bindings

    with _blueprint_lock:
        if _blueprint_stream is None:
            _blueprint_stream = _rerun().RecordingStream._from_native(rerun_bindings.new_blueprint(
                application_id="needlesim", make_default=False, make_thread_default=False, default_enabled=True))
        _blueprint_stream.set_time("blueprint", sequence=0)
        storage = _blueprint_stream.memory_recording().storage
        default_blueprint(three_d).to_blueprint()._log_to_stream(_blueprint_stream)
        rerun_bindings.save(path=str(path), default_blueprint=storage, recording=stream.to_native(), write_footer=True)


def check_record_path(path: str | Path, key: str = "path", out_dir: str | Path | None = None) -> Path:
    """``path`` if a recording may be written there, else ValueError starting with ``key``: it must end
    in ``.rrd``, not be a directory, lie outside the result directory ``out_dir`` (which a run
    replaces as a whole), and be a new file in a writable directory or a needlesim recording (its
    Rerun application id is ``needlesim``) that may be overwritten."""
    path = Path(path)
    where = f"{key} {path}"
    if path.suffix != ".rrd":
        raise ValueError(f"{where}: the recording file must end in .rrd")
    if path.is_dir():
        raise ValueError(f"{where} is a directory; give a file name ending in .rrd")
    if out_dir is not None:
        out = Path(out_dir).resolve()
        if path.resolve() == out or out in path.resolve().parents:
            raise ValueError(f"{where} is inside the result directory {out_dir}, which a run replaces; "
                             "record elsewhere")
    if path.exists() and not path.is_file():   # a FIFO or a device: opening it to read would block
        raise ValueError(f"{where} is not a regular file; give a file name ending in .rrd")
    if path.exists():
        from rerun.chunk import RrdReader

        try:
            ours = any(entry.application_id == "needlesim" for entry in RrdReader(path).recordings())
        except Exception:  # the reader raises its own error types for anything that is not a recording
            ours = False
        if not ours:
            raise ValueError(f"{where} exists and is not a needlesim recording; needlesim overwrites only its "
                             "own recordings: give a new path, or remove it yourself")
        if not os.access(path, os.W_OK):
            raise ValueError(f"{where} is not writable")
        return path
    ancestor = path.parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir() or not os.access(ancestor, os.W_OK | os.X_OK):
        raise ValueError(f"{where}: cannot write in {ancestor}")
    return path


def _points_mm(name: str, points) -> np.ndarray:
    array = validation.finite(name, points)
    if array.ndim != 2 or array.shape[1] != 3 or array.shape[0] < 1:
        raise ValueError(f"{name} must be an (N, 3) array of x, y, z in mm, got shape {array.shape}")
    return array


def _quaternion_z_to(axis) -> list[float]:
    """The rotation ``(x, y, z, w)`` taking ``+z`` (the axis of Rerun's and MuJoCo's cylinders) to the
    unit vector ``axis``, the shortest one."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    if a[2] < -1.0 + 1e-12:
        return [1.0, 0.0, 0.0, 0.0]   # half a turn about x
    q = np.array([-a[1], a[0], 0.0, 1.0 + a[2]])   # (z cross a, 1 + z . a), normalised
    return list(q / np.linalg.norm(q))


def _plot_path(key: str) -> str:
    parts = key.split("/")
    if len(parts) != 2 or not all(_NAME.match(p) for p in parts):
        raise ValueError(f"values keys must read 'quantity/source' (letters, digits, _ . -), got {key!r}")
    return f"plots/{key}"


def default_blueprint(three_d: bool = False):
    """The one-screen layout sent with every recording: the 3D scene over the ultrasound image on the
    left, the plots of :data:`PLOT_VIEWS` on the right (``tip_x_mm`` only if ``three_d``), the depth
    timeline selected."""
    import rerun.blueprint as rrb

    whole = rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
    span = {"time_ranges": [rrb.VisibleTimeRange(timeline, range=whole) for timeline in ("depth_um", "sim_time")],
            "axis_x": rrb.TimeAxis(view_range=whole)}  # every plot shows the whole insertion
    plots = [rrb.TimeSeriesView(origin=f"plots/{group[0]}", name=group[0], **span) if len(group) == 1 else
             rrb.TimeSeriesView(origin="plots", contents=[f"+ plots/{q}/**" for q in group], name=" / ".join(group),
                                **span)
             for group in PLOT_VIEWS if three_d or group != ("tip_x_mm",)]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial3DView(origin="world", name="world (mm)"),
                         rrb.Spatial2DView(origin="ultrasound", name="ultrasound (rows x, columns y)"), row_shares=[3, 1]),
            rrb.Vertical(*plots),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=DEPTH),
        collapse_panels=False,
    )


class NeedleRecorder:
    """Writes one insertion to a ``.rrd`` file (see the module docstring for paths and timelines).

    ``path``: the file (parent folders are created); ``scene_rate_hz``: most 3D frames per second of
    simulated time; ``tip_path_spacing_mm``: tip travel between tip-path points;
    ``probe_half_size_mm``: half the drawn imaging plane (default: half a 128-pixel image); ``name``: the
    recording's name shown in the viewer; ``three_d``: a 3D run (the ``tip_x_mm`` plots, module
    docstring). Use as a context manager, or call :meth:`close`.
    """

    @atomic
    def __init__(self, path: str | Path, *, scene_rate_hz: float = 20.0, tip_path_spacing_mm: float = 0.5,
                 probe_half_size_mm: float = 4.1, name: str = "needlesim", three_d: bool = False):
        rr = _rerun()
        self.path = Path(path)
        self.scene_period_s = 1.0 / float(validation.positive("scene_rate_hz", scene_rate_hz))
        self.tip_path_spacing_mm = float(validation.positive("tip_path_spacing_mm", tip_path_spacing_mm))
        self.probe_half_size_mm = float(validation.positive("probe_half_size_mm", probe_half_size_mm))
        self.three_d = bool(three_d)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        _sweep_finished_streams()
        self._rec = rr.RecordingStream("needlesim", send_properties=True)
        self._rec.set_log_time_enabled(False)
        self._rec.set_log_tick_enabled(False)
        _save_with_blueprint(self._rec, self.path, self.three_d)
        self._rec.send_recording_name(name)
        self._rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)
        self._rec.log("world/axes", rr.Arrows3D(
            vectors=[[20, 0, 0], [0, 20, 0], [0, 0, 40]],
            colors=[(200, 60, 60), (60, 200, 60), (60, 100, 230)],
            labels=["x (mm)", "y: steering plane (mm)", "z: insertion axis (mm)"], show_labels=True), static=True)
        self._rows: list[tuple[float, float, dict]] = []
        self._plot_keys: set[str] = set()
        self._last_frame_s = -math.inf
        self._pending: tuple | None = None
        self._tip_path: list[np.ndarray] = []
        self._styled: set[str] = set()
        self._frames: dict[str, tuple] = {}
        self._queued_rows = 0
        self._flushed_s = 0.0
        self._closed = False
        self._failed: OSError | None = None   # the error of a write that did not reach the file

    # ------------------------------------------------------------------ time and static scene

    @atomic
    def log_scene(self, *, tissue_z_mm: tuple[float, float], layer_starts_mm=(0.0,), layer_labels=None,
                  template_z_mm: float | None = None, half_width_mm: float = 30.0) -> None:
        """The static scene: the tissue block from ``tissue_z_mm = (surface, far end)`` [mm], cut into
        layers at ``layer_starts_mm`` (depths below the surface, the first 0; layers starting beyond
        the far end are not drawn), labelled with ``layer_labels``; the fixed template's tissue-side
        face at ``template_z_mm`` (``None``: no template, as on the base-clamped bench, whose moving
        clamp :meth:`log_frame` draws). ``half_width_mm``: half the block's lateral size (drawn size)."""
        rr = _rerun()
        surface, far = (float(v) for v in validation.finite("tissue_z_mm", tissue_z_mm))
        if not far > surface:
            raise ValueError(f"tissue_z_mm must be (surface, far end) with far end > surface, got {tissue_z_mm}")
        starts = np.atleast_1d(validation.nonnegative("layer_starts_mm", layer_starts_mm))
        half = float(validation.positive("half_width_mm", half_width_mm))
        ends = np.append(starts[1:], far - surface)
        labels = layer_labels or [f"layer {i}" for i in range(starts.size)]
        for i, (start, end) in enumerate(zip(starts, ends)):
            z0, z1 = surface + start, min(surface + end, far)
            if z1 <= z0:
                continue
            self._rec.log(f"world/tissue/layer_{i}", rr.Boxes3D(
                centers=[[0.0, 0.0, 0.5 * (z0 + z1)]], half_sizes=[[half, half, 0.5 * (z1 - z0)]],
                colors=[_LAYER_COLOURS[i % len(_LAYER_COLOURS)]], fill_mode="solid", labels=[labels[i]]),
                static=True)
        if template_z_mm is not None:
            z = float(validation.finite("template_z_mm", template_z_mm))
            self._rec.log("world/template", rr.Boxes3D(centers=[[0.0, 0.0, z - 5.0]], half_sizes=[[25.0, 25.0, 5.0]],
                                                       colors=[(150, 150, 160, 160)], fill_mode="solid",
                                                       labels=["fixed template"]), static=True)

    @atomic
    def log_target(self, target_mm, *, surface_z_mm: float) -> None:
        """``world/target``: the point ``target_mm = (x, y, depth)`` [mm] in template coordinates
        (conventions), drawn at world ``(x, y, surface_z_mm + depth)`` as a small sphere (static)."""
        rr = _rerun()
        x, y, depth = (float(v) for v in validation.finite("target_mm", target_mm).reshape(3))
        surface = float(validation.finite("surface_z_mm", surface_z_mm))
        self._rec.log("world/target", rr.Points3D([[x, y, surface + depth]], radii=[_TARGET_RADIUS_MM],
                                                  colors=[_TARGET_COLOUR], labels=["target"], show_labels=True),
                      static=True)

    @atomic
    def log_obstacles(self, obstacles, *, surface_z_mm: float) -> None:
        """``world/obstacles/<name>``: each of a scenario's ``obstacles``
        (:class:`~needlesim.scenario.Obstacle`, template coordinates) as a solid cylinder or box in
        the world, its centre moved to ``z = surface_z_mm + depth`` [mm] (static); the solids of
        :func:`needlesim.obstacles.solid`, where the MuJoCo scene puts its geoms ``obstacle_<name>``."""
        rr = _rerun()
        from needlesim.obstacles import Cylinder, solid

        surface = float(validation.finite("surface_z_mm", surface_z_mm))
        for obstacle in obstacles:
            if not _NAME.match(obstacle.name):
                raise ValueError(f"obstacle names must be letters, digits, _ . -, got {obstacle.name!r}")
            shape = solid(obstacle)
            centre = shape.center + [0.0, 0.0, surface]
            common = {"centers": [centre], "colors": [_OBSTACLE_COLOUR], "fill_mode": "solid",
                      "labels": [obstacle.name]}
            if isinstance(shape, Cylinder):
                archetype = rr.Cylinders3D(lengths=[2.0 * shape.half_length], radii=[shape.radius],
                                           quaternions=[_quaternion_z_to(shape.axis)], **common)
            else:
                archetype = rr.Boxes3D(half_sizes=[shape.half_size], **common)
            self._rec.log(f"world/obstacles/{obstacle.name}", archetype, static=True)

    @atomic
    def log_scenario_objects(self, scenario, *, surface_z_mm: float) -> None:
        """:meth:`log_target` (if the scenario has a ``[target]``) and :meth:`log_obstacles` of
        ``scenario``, with the tissue surface at world ``z = surface_z_mm`` [mm]."""
        if scenario.target.defined:
            self.log_target((scenario.target.x_mm, scenario.target.y_mm, scenario.target.depth_mm),
                            surface_z_mm=surface_z_mm)
        self.log_obstacles(scenario.obstacles, surface_z_mm=surface_z_mm)

    # ------------------------------------------------------------------ 3D frames

    def frame_due(self, time_s: float) -> bool:
        """Whether a 3D frame at ``time_s`` [s] would be logged now (``scene_rate_hz`` decimation), so a
        caller can skip computing a shape nobody records."""
        return time_s - self._last_frame_s >= self.scene_period_s - 1e-12

    @atomic
    def log_frame(self, time_s: float, depth_mm: float, needle_mm, *, guide_mm=None, lateral_force_N=None,
                  bevel_sign=None, probe_z_mm=None, clamp_mm=None,
                  model_shapes_mm: dict | None = None, bevel_direction=None, force: bool = False) -> bool:
        """One 3D frame at ``time_s`` [s], ``depth_mm`` [mm]: the needle centreline ``needle_mm``
        ((N, 3) x, y, z in mm, base to tip); the guide's contact point ``guide_mm`` (x, y, z) with the
        guide force ``lateral_force_N`` (``F_y``, or ``(F_x, F_y)``) [N] drawn there; the bevel at
        the tip, along ``bevel_direction`` (a unit (x, y, z) vector) or else ``+-y`` by
        ``bevel_sign``; the imaging plane at
        ``probe_z_mm``; the moving base clamp at ``clamp_mm`` (x, y, z of its face);
        ``model_shapes_mm``: ``{name: (M, 3)}`` lockstep model shapes.

        Logged only when ``scene_rate_hz`` allows (or ``force``); returns whether it was logged. A
        skipped call only keeps its arguments (not copied: the newest is written on :meth:`close`), so
        a simulation may call this every step at almost no cost.
        """
        _check_time("log_frame", time_s, depth_mm)
        args = (float(time_s), float(depth_mm), needle_mm, guide_mm, lateral_force_N, bevel_sign, probe_z_mm,
                clamp_mm, model_shapes_mm, bevel_direction)
        if not force and not self.frame_due(time_s):
            self._pending = partial(tuple, args)
            return False
        self._write_frame(*args)
        return True

    def _style(self, entity: str, archetype) -> None:
        # ``archetype`` is a callable so that an entity already styled costs nothing
        """Log an entity's look (colours, sizes, labels) once, as static data; frames then carry only
        positions, which keeps a frame cheap (static components apply at every time)."""
        if entity not in self._styled:
            self._styled.add(entity)
            self._rec.log(entity, archetype(), static=True)

    def _queue(self, entity: str, archetype, time_depth: tuple[float, float], instances: bool = False,
               **fields) -> None:
        """Buffer one row of ``entity`` at ``time_depth = (time_s, depth_mm)``; :meth:`_flush_frames`
        sends each entity's rows as columns (one ``send_columns`` per entity instead of one ``log``
        per row). A row holds one instance of each field, or with ``instances`` an array of them."""
        times, depths, columns, _, _ = self._frames.setdefault(entity, ([], [], {}, archetype, instances))
        times.append(time_depth[0])
        depths.append(time_depth[1])
        for name, value in fields.items():
            columns.setdefault(name, []).append(value)

    def _flush_frames(self) -> None:
        for entity, (times, depths, columns, archetype, instances) in self._frames.items():
            if not times:
                continue
            if instances:
                lengths = [len(v) for v in next(iter(columns.values()))]
                batch = archetype.columns(**{k: np.concatenate(v) for k, v in columns.items()}).partition(lengths)
            else:
                batch = archetype.columns(**columns)
            self._rec.send_columns(entity, indexes=self._time_columns(np.array(times), np.array(depths)), columns=batch)
            times.clear(), depths.clear()
            for values in columns.values():
                values.clear()
        self._queued_rows = 0

    def _write_frame(self, time_s, depth_mm, needle, guide_mm, lateral_force_N, bevel_sign, probe_z_mm,
                     clamp_mm, model_shapes_mm, bevel_direction=None) -> None:
        rr = _rerun()
        self._pending = None
        self._last_frame_s = time_s
        when = (time_s, depth_mm)
        needle = _points_mm("needle_mm", needle)
        tip = needle[-1]
        if not self._tip_path or np.linalg.norm(tip - self._tip_path[-1]) >= self.tip_path_spacing_mm:
            self._tip_path.append(tip.copy())
        self._style("world/needle", lambda: rr.LineStrips3D.from_fields(colors=[_NEEDLE_COLOUR], radii=[0.635]))
        self._queue("world/needle", rr.LineStrips3D, when, strips=needle)
        path = np.array(self._tip_path if np.array_equal(self._tip_path[-1], tip) else [*self._tip_path, tip])
        self._style("world/tip_path", lambda: rr.LineStrips3D.from_fields(colors=[(230, 50, 50)], radii=[0.3]))
        self._queue("world/tip_path", rr.LineStrips3D, when, strips=path)
        if bevel_direction is not None or bevel_sign is not None:
            vector = (_BEVEL_ARROW_MM * validation.finite("bevel_direction", bevel_direction).reshape(3)
                      if bevel_direction is not None else
                      [0.0, _BEVEL_ARROW_MM * float(validation.finite("bevel_sign", bevel_sign)), 0.0])
            self._style("world/bevel", lambda: rr.Arrows3D.from_fields(colors=[(250, 200, 30)], labels=["bevel"]))
            self._queue("world/bevel", rr.Arrows3D, when, origins=tip, vectors=vector)
        if guide_mm is not None:
            guide = validation.finite("guide_mm", guide_mm)
            self._style("world/guide", lambda: rr.Boxes3D.from_fields(half_sizes=[[6.0, 3.0, 1.5]], colors=[(90, 90, 220, 200)],
                                                                      fill_mode="solid", labels=["actuated guide"]))
            self._queue("world/guide", rr.Boxes3D, when, centers=guide)
            if lateral_force_N is not None:
                force = np.atleast_1d(validation.finite("lateral_force_N", lateral_force_N)).ravel()
                if force.size == 1:   # y only (the planar force)
                    force_xy, label = (0.0, float(force[0])), f"F_l {float(force[0]):+.2f} N"
                elif force.size == 2:
                    force_xy, label = (float(force[0]), float(force[1])), f"F_l {math.hypot(*force):.2f} N"
                else:
                    raise ValueError(f"lateral_force_N must be F_y or (F_x, F_y) [N], got {force.size} values")
                self._style("world/lateral_force", lambda: rr.Arrows3D.from_fields(colors=[(60, 200, 230)]))
                self._queue("world/lateral_force", rr.Arrows3D, when, origins=guide,
                            vectors=[_FORCE_ARROW_MM_PER_N * force_xy[0], _FORCE_ARROW_MM_PER_N * force_xy[1], 0.0],
                            labels=label)
        if clamp_mm is not None:
            clamp = validation.finite("clamp_mm", clamp_mm)
            self._style("world/clamp", lambda: rr.Boxes3D.from_fields(half_sizes=[[12.0, 12.0, 7.5]], colors=[(150, 150, 160, 160)],
                                                                      fill_mode="solid", labels=["base clamp"]))
            self._queue("world/clamp", rr.Boxes3D, when, centers=clamp - [0.0, 0.0, 7.5])
        if probe_z_mm is not None:
            z = float(validation.finite("probe_z_mm", probe_z_mm))
            half = self.probe_half_size_mm
            self._style("world/probe", lambda: rr.Boxes3D.from_fields(half_sizes=[[half, half, 0.05]], colors=[(255, 255, 255, 90)],
                                                                      fill_mode="solid", labels=["ultrasound plane"]))
            self._queue("world/probe", rr.Boxes3D, when, centers=[0.0, 0.0, z])
        for name, shape in (model_shapes_mm or {}).items():
            if not _NAME.match(name):
                raise ValueError(f"model_shapes_mm names must be letters, digits, _ . -, got {name!r}")
            entity = f"world/models/{name}"
            colour = _MODEL_COLOURS[sum(e.startswith("world/models/") for e in self._styled) % len(_MODEL_COLOURS)]
            self._style(entity, lambda c=colour, n=name: rr.LineStrips3D.from_fields(colors=[c], radii=[0.3], labels=[n]))
            self._queue(entity, rr.LineStrips3D, when, strips=_points_mm(f"model_shapes_mm[{name}]", shape))
        self._queued_rows += 1
        if self._queued_rows >= _FRAME_FLUSH_COUNT:
            self._flush_frames()

    # ------------------------------------------------------------------ 2D ultrasound

    @atomic
    def log_ultrasound(self, time_s: float, image, detected_xy_mm, true_xy_mm, *, depth_mm: float,
                       pixel_mm: float | None = None, centre_mm=(0.0, 0.0)) -> None:
        """One ultrasound frame: ``image`` (rows along x, columns along y, float in [0, 1] or uint8; see
        :mod:`needlesim.ultrasound`), the tracker's detected and the true needle centre ``(x, y)`` [mm]
        (``None``: not found / not in the plane), drawn on the image in pixel coordinates of the
        grid ``pixel_mm`` (default :data:`needlesim.ultrasound.PIXEL_MM`) centred on ``centre_mm``.
        The detected ``y`` is also plotted as ``plots/tip_mm/ultrasound`` (the imaging plane follows
        just behind the tip), and in a 3D recording its ``x`` as ``plots/tip_x_mm/ultrasound``. The
        image's axes are drawn once, as ``ultrasound/axes``: ``y`` along the columns (right), ``x``
        along the rows (down)."""
        _check_time("log_ultrasound", time_s, depth_mm)
        rr = _rerun()
        from needlesim.ultrasound import PIXEL_MM, ImageGeometry

        pixels = np.asarray(image)
        if pixels.ndim != 2 or min(pixels.shape) < 1:
            raise ValueError(f"image must be a 2D array (rows, cols), got shape {pixels.shape}")
        if pixels.dtype != np.uint8:
            # in the image's own float type (float32 images stay float32: a tenth of the cost of float64)
            scaled = (pixels if pixels.dtype.kind == "f" else validation.finite("image", pixels)) * 255.0
            if not np.isfinite(scaled).all():
                raise ValueError("image must be finite, got NaN or infinite pixels")
            np.clip(scaled, 0.0, 255.0, out=scaled)
            pixels = np.rint(scaled, out=scaled).astype(np.uint8)
        geometry = ImageGeometry(pixels.shape, float(validation.positive(
            "pixel_mm", PIXEL_MM if pixel_mm is None else pixel_mm)), tuple(validation.finite("centre_mm", centre_mm)))
        when = (float(time_s), float(depth_mm))
        rows, cols = pixels.shape
        self._style("ultrasound/axes", lambda: rr.Arrows2D(
            origins=[[0.0, 0.0], [0.0, 0.0]], vectors=[[0.3 * cols, 0.0], [0.0, 0.3 * rows]],
            colors=[(60, 200, 60), (200, 60, 60)], labels=["y (mm)", "x (mm)"], show_labels=True))
        self._queue("ultrasound/image", rr.Image, when, buffer=pixels.tobytes(),
                    format=rr.components.ImageFormat(cols, rows, color_model="L", channel_datatype="U8"))
        for name, point, colour in (("detected", detected_xy_mm, (40, 220, 40)), ("true", true_xy_mm, (230, 40, 40))):
            entity = f"ultrasound/{name}"
            self._style(entity, lambda c=colour, n=name: rr.Points2D.from_fields(colors=[c], radii=[1.5], labels=[n]))
            if point is None:
                self._queue(entity, rr.Points2D, when, instances=True, positions=np.zeros((0, 2)))
                continue
            x_mm, y_mm = validation.finite(f"{name}_xy_mm", point)
            row, col = geometry.pixel_of(x_mm, y_mm)
            self._queue(entity, rr.Points2D, when, instances=True, positions=np.array([[col, row]]))
        self._queued_rows += 1
        if self._queued_rows >= _FRAME_FLUSH_COUNT:
            self._flush_frames()
        if detected_xy_mm is not None:
            values = {"tip_mm/ultrasound": float(detected_xy_mm[1])}
            if self.three_d:
                values["tip_x_mm/ultrasound"] = float(detected_xy_mm[0])
            self.log_scalars(time_s, depth_mm, values)

    # ------------------------------------------------------------------ plots

    @atomic
    def log_scalars(self, time_s: float, depth_mm: float, values: dict) -> None:
        """One sample of several plots: ``values`` maps ``"quantity/source"`` to a number; non-finite
        values (NaN: not available at this sample) are skipped. Buffered, sent as columns. A time or
        depth that is not a finite number is refused (ValueError naming it), as it would make Rerun
        refuse the whole batch it is sent in."""
        _check_time("log_scalars", time_s, depth_mm)
        if not self._plot_keys.issuperset(values):
            for key in values:
                _plot_path(key)
            self._plot_keys.update(values)
        self._rows.append((time_s, depth_mm, dict(values)))
        if len(self._rows) >= _SCALAR_FLUSH_ROWS:
            self._flush_scalars()
        if time_s - self._flushed_s >= FLUSH_PERIOD_S:
            self.flush(time_s)

    @atomic
    def flush(self, time_s: float | None = None) -> None:
        """Send everything buffered and flush the file (done every :data:`FLUSH_PERIOD_S` of
        simulated time by :meth:`log_scalars`; ``time_s``: the time reached)."""
        self._flush_scalars()
        self._flush_frames()
        self._flush_file()
        if time_s is not None:
            self._flushed_s = time_s

    @atomic
    def log_series(self, time_s, depth_mm, values: dict) -> None:
        """Whole curves at once: ``time_s`` [s] and ``depth_mm`` [mm] are equal-length arrays and
        ``values`` maps ``"quantity/source"`` to an array of the same length (NaN entries skipped)."""
        t = validation.finite("time_s", time_s).ravel()
        d = validation.finite("depth_mm", depth_mm).ravel()
        if t.shape != d.shape:
            raise ValueError(f"depth_mm must have the length of time_s ({t.size}), got {d.size}")
        for key, column in values.items():
            path = _plot_path(key)
            v = np.asarray(column, dtype=float).ravel()
            if v.shape != t.shape:
                raise ValueError(f"values[{key!r}] must have the length of time_s ({t.size}), got {v.size}")
            keep = np.isfinite(v)
            self._send_columns(path, t[keep], d[keep], v[keep])

    @staticmethod
    def _time_columns(t: np.ndarray, d: np.ndarray) -> list:
        rr = _rerun()
        return [rr.TimeColumn(TIME, duration=t), rr.TimeColumn(DEPTH, sequence=np.round(d * 1000.0).astype(np.int64))]

    def _send_columns(self, path: str, t: np.ndarray, d: np.ndarray, v: np.ndarray) -> None:
        if v.size:
            self._rec.send_columns(path, indexes=self._time_columns(t, d), columns=_rerun().Scalars.columns(scalars=v))

    def _flush_scalars(self) -> None:
        if not self._rows:
            return
        t = np.array([row[0] for row in self._rows], dtype=float)
        d = np.array([row[1] for row in self._rows], dtype=float)
        for key in sorted(self._plot_keys):
            v = np.array([row[2].get(key, math.nan) for row in self._rows], dtype=float)
            keep = np.isfinite(v)
            self._send_columns(_plot_path(key), t[keep], d[keep], v[keep])
        self._rows.clear()

    # ------------------------------------------------------------------ a bench, as it runs

    def attach(self, testbed) -> None:
        """Record ``testbed`` (a bench of either engine, :mod:`needlesim.bench`, usually just reset)
        from now on.

        Logs its static scene (tissue block and layers from the scene geometry, the template, the
        scenario's target and obstacles on the template bench), its current state and latest
        ultrasound frame (frame 0 after a reset), then through the testbed's hooks (any hook
        already set is still called, after the recorder):

        * ``on_step``, every time step: the plots ``tip_mm/truth`` (``testbed.tip_mm``; with
          ``three_d`` also ``tip_x_mm/truth``, ``testbed.tip_x_mm``),
          ``base_force_N/measured`` and ``sensor_moment_Nm/measured`` (the base sensor's ``F`` and
          ``M_R``, y), ``lateral_force_N/measured`` (guide sensor, y) and ``lateral_force_N/setpoint``
          (in force mode), ``rotation_deg/stage``, ``bevel_sign/stage`` (its cosine) and
          ``bevel_sign/truth`` (y of ``testbed.bevel_direction``); at the scene rate the 3D frame: the
          true needle polyline, tip path, guide (position and true contact force), the probe plane at
          the latest frame's z, the bevel arrow along ``testbed.bevel_direction``, the moving clamp on
          the base-clamped bench;
        * ``on_frame``, every ultrasound frame: :meth:`log_ultrasound` (image, detected and true
          centre, and ``plots/tip_mm/ultrasound``).

        Times are ``testbed.time_s`` and depths ``testbed.depth_mm``; the world is the scene's frame in
        mm (module docstring).
        """
        for name in ("on_step", "on_frame", "geometry", "scenario", "polyline_m", "measurements"):
            if not hasattr(testbed, name):
                raise ValueError(f"testbed must be a bench of needlesim.bench (it has no {name!r})")
        geometry = testbed.geometry
        self.log_scene(tissue_z_mm=(geometry.surface_z_m / MM, geometry.tissue_end_z_m / MM),
                       layer_starts_mm=np.asarray(geometry.layer_start_m) / MM,
                       layer_labels=[f"K = {layer.stiffness_kPa:g} kPa" for layer in testbed.scenario.tissue.layers],
                       template_z_mm=None if geometry.template_z_m is None else geometry.template_z_m[1] / MM)
        if geometry.kind == "template":   # the scene's obstacle geoms are on the template bench only
            self.log_scenario_objects(testbed.scenario, surface_z_mm=geometry.surface_z_m / MM)
        previous_step, previous_frame = testbed.on_step, testbed.on_frame

        def on_step(bench) -> None:
            self._record_step(bench)
            if previous_step is not None:
                previous_step(bench)

        def on_frame(frame) -> None:
            self._record_ultrasound(testbed, frame)
            if previous_frame is not None:
                previous_frame(frame)

        testbed.on_step, testbed.on_frame = on_step, on_frame
        if testbed.ultrasound is not None:
            self._record_ultrasound(testbed, testbed.ultrasound)
        self._record_step(testbed)

    @atomic
    def _record_step(self, testbed) -> None:
        """The plots of one physics step, and the 3D frame when the scene rate allows (else only a
        note to draw the testbed's newest state on close; nothing is computed)."""
        time_s, depth_mm = testbed.time_s, testbed.depth_mm
        reading = testbed.measurements
        rotation_deg = testbed.sensors["rotation_deg"]
        values = {"tip_mm/truth": testbed.tip_mm,
                  "base_force_N/measured": float(reading["base_force_N"][1]),
                  "sensor_moment_Nm/measured": float(reading["base_moment_about_sensor_Nm"][1]),
                  "rotation_deg/stage": rotation_deg,
                  "bevel_sign/stage": math.cos(math.radians(rotation_deg)),
                  "bevel_sign/truth": float(testbed.bevel_direction[1])}
        guide = reading["guide_force_N"]
        if guide is not None:
            values["lateral_force_N/measured"] = float(guide[1])
            if testbed.guide_mode == "force":
                values["lateral_force_N/setpoint"] = float(testbed.guide_setpoint_N[1])
        if self.three_d:
            values["tip_x_mm/truth"] = testbed.tip_x_mm
        self.log_scalars(time_s, depth_mm, values)
        if self.frame_due(time_s):
            args = self._testbed_frame(testbed)
            if args is not None:
                self._write_frame(*args)
        else:
            self._pending = partial(self._testbed_frame, testbed)

    @staticmethod
    def _testbed_frame(testbed) -> tuple | None:
        """:meth:`_write_frame`'s arguments for the testbed's current state (None if it is not
        finite, e.g. after a diverged step)."""
        needle = testbed.polyline_m() / MM
        if not np.all(np.isfinite(needle)):
            return None
        geometry = testbed.geometry
        guide_mm = lateral_force_N = clamp_mm = None
        if geometry.guide_z_m is not None:
            sensors = testbed.sensors
            gx, gy = sensors["guide_position_mm"]
            guide_mm = [gx, gy, geometry.guide_z_m / MM]
            lateral_force_N = sensors["guide_force_N"] if testbed.scenario.is_3d else sensors["guide_force_N"][1]
        if geometry.kind == "base_clamped":
            clamp_mm = [0.0, 0.0, 0.5 * (needle[0, 2] + needle[1, 2])]
        frame = testbed.ultrasound
        return (testbed.time_s, testbed.depth_mm, needle, guide_mm, lateral_force_N, None,
                None if frame is None else frame.probe_z_mm, clamp_mm, None, testbed.bevel_direction)

    @atomic
    def _record_ultrasound(self, testbed, frame) -> None:
        geometry = testbed.ultrasound_geometry
        self.log_ultrasound(frame.time_s, frame.image, frame.detected_xy_mm, frame.true_xy_mm,
                            depth_mm=testbed.depth_mm, pixel_mm=geometry.pixel_mm, centre_mm=geometry.centre_mm)

    # ------------------------------------------------------------------ closing

    @atomic
    def close(self) -> None:
        """Write the newest skipped frame and the buffered scalars, flush and close the file
        (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._flush_scalars()
            pending, self._pending = self._pending, None
            args = None if pending is None else pending()
            if args is not None:
                self._write_frame(*args)
        finally:
            try:
                self._flush_frames()
            finally:
                try:
                    self._flush_file()
                finally:
                    self._disconnect()

    def _flush_file(self) -> None:
        """Wait for what was sent to reach the file, at most :data:`FLUSH_TIMEOUT_S`: on a full disk,
        a FIFO nobody reads or a file size limit (``ulimit -f``) Rerun's writer stops and would be
        waited for forever; an OSError naming the file instead (at once once it has failed)."""
        if self._failed is not None:
            raise self._failed
        try:
            self._rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except Exception as error:   # Rerun raises its own error types on a timeout
            self._failed = OSError(errno.EIO, f"the recording could not be written within {FLUSH_TIMEOUT_S:g} s "
                                   f"(disk full, file size limit, or a FIFO nobody reads?): "
                                   f"{' '.join(str(error).split())}", str(self.path))
            raise self._failed from None

    def _disconnect(self) -> None:
        """Close the file. Rerun's ``disconnect`` (and its exit handler) wait for its writer, which
        after a failed write never finishes: then the wait is bounded and Rerun's exit handler
        unregistered (``rerun.unregister_shutdown``), so the process still ends."""
        closing = threading.Thread(target=self._rec.disconnect, daemon=True, name="needlesim-recording-close")
        closing.start()
        closing.join(FLUSH_TIMEOUT_S if self._failed is None else 1.0)
        if closing.is_alive():
            global _stream_wedged
            _stream_wedged = True
            _rerun().unregister_shutdown()
            if self._failed is None:
                self._failed = OSError(errno.EIO, f"the recording could not be closed within {FLUSH_TIMEOUT_S:g} s "
                                       "(disk full, file size limit, or a FIFO nobody reads?)", str(self.path))
                raise self._failed

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------- a run's curves


def _model_tip_plots(series: dict) -> dict[str, str]:
    """``{series key: "tip_mm/<name>"}`` for the run's model tip series, ``<name>_tip_mm`` (an
    estimator's ``model<k>_estimate_tip_mm`` as ``model<k>``)."""
    return {key: f"tip_mm/{key[:-len('_tip_mm')].removesuffix('_estimate')}" for key in series
            if key.endswith("_tip_mm")}


def record_result_series(recorder: NeedleRecorder, result) -> dict[str, str]:
    """Add a result's lockstep model curves to ``recorder`` (attached to the run's bench).

    Every model tip series of ``result.series`` (``model_tip_mm``, ``model<k>_estimate_tip_mm``, any
    ``<name>_tip_mm``) becomes ``plots/tip_mm/<name>`` (``model``, ``model5``, ...) and its error to the
    sampled truth ``series["tip_mm"]``, ``plots/tip_error_mm/<name>`` [mm], at the model steps:
    ``sim_time`` = ``series["time_s"]`` (the time step at which the sample was taken, at most one
    step after the depth was reached) and ``depth_mm``. The truth itself is already plotted at every
    time step by :meth:`NeedleRecorder.attach`, and so is a source the recorder already plots
    (``ultrasound``: every frame's detected tip): then only its error is added. Returns
    ``{series key: plot}`` of the curves added.
    """
    series = {key: np.asarray(value, dtype=float) for key, value in result.series.items()}
    for key in ("depth_mm", "time_s", "tip_mm"):
        if key not in series:
            raise ValueError(f"result must be a run's result with a {key!r} series, got keys {sorted(series)}")
    plots = _model_tip_plots(series)
    values = {f"tip_error_mm/{plot.split('/')[1]}": series[key] - series["tip_mm"] for key, plot in plots.items()}
    plots = {key: plot for key, plot in plots.items() if plot not in recorder._plot_keys}
    values.update({plot: series[key] for key, plot in plots.items()})
    recorder.log_series(series["time_s"], series["depth_mm"], values)
    return plots


def run_recorded(scenario, engine: str, path: str | Path, runs: int = 1):
    """Run ``scenario`` on ``engine`` and record it to ``path``; returns the run's result.

    A recorder is attached to the (first) bench of the run, so every time step and ultrasound frame
    is logged as it happens, then the lockstep models' curves are added from the result
    (:func:`record_result_series`); the recording is closed (readable) even when the run is
    interrupted.
    """
    from needlesim.runner import run

    with NeedleRecorder(path, scene_rate_hz=SIM_SCENE_RATE_HZ, name=str(scenario.source or scenario.name),
                        three_d=scenario.is_3d) as recorder:
        result = run(scenario, engine=engine, runs=runs, recorder=recorder)
        record_result_series(recorder, result)
    return result
