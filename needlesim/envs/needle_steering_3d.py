"""Gymnasium environment: steer a bevel-tip needle in 3D to a target in the transverse plane.

``needlesim/NeedleSteering3D-v0`` (:class:`NeedleSteering3DEnv`) is the steering env of
:mod:`needlesim.envs.needle_steering` in both lateral axes: the same bench and engines (the MuJoCo
testbed, ``engine="sim"``, the default, or the energy-model bench in both axes, ``engine="model"``,
:class:`~needlesim.model_bench.ModelBench` with ``planar=False``), the same sensor chain read in
both axes, the same units conventions (``action_units``, ``observation_units``: ``physical =
offset + scale * value`` per row), randomization, observation modes and rendering (a subclass:
those keyword arguments work here). An episode is one insertion from the scenario's pre-insertion
to its final depth ``d_final``; the goal is a target ``(x*, y*)`` at that depth, drawn per episode
(below). Axes, signs and units: :mod:`needlesim.conventions` (the roll angle ``phi``: the bevel
pushes along ``(-sin phi, cos phi)``).

Target: ``(x*, y*)`` [mm] uniform in ``target_x_range_mm`` x ``target_y_range_mm`` (default
-3 .. 3 by -10 .. 10 mm; ``reset(options={"target_xy_mm": (x, y)})`` fixes it), at the final depth,
drawn after the base env's draws (tissue, noise), so seed ``s`` runs the base env's episode ``s``.
The ranges must lie within the tracker's view, ``|x| <= 4`` mm (half the transverse image's 8 mm
along ``x``, the beam: :data:`needlesim.sensor_chain.ULTRASOUND_FIELD_MM`) and ``|y| <= 16`` mm.
Reach: on ch6/control4 the unsteered needle ends 11.6 mm along its bevel direction (any direction,
by the roll), and a 3 N guide force moves the final tip by about 10 mm along the force (10 N: 34
mm), so the default targets are reached with a fraction of the guide's force, keeping the needle
inside the image's ``x`` range (beyond it the tracker holds its last detection and the frame age
grows).

Action space (``Box(3,)``, float32; normalized by default, ``action_units="physical"`` for N and
deg/s)

===  ===========================================  ==========  =================  =====  ======  =====
row  action                                       normalized  physical           scale  offset  unit
===  ===========================================  ==========  =================  =====  ======  =====
0    guide force command ``F_lx``, held           -1 .. 1     -F_max .. F_max    F_max  0       N
1    guide force command ``F_ly``, held           -1 .. 1     -F_max .. F_max    F_max  0       N
2    roll-rate command ``omega``, held            -1 .. 1     -w_max .. w_max    w_max  0       deg/s
===  ===========================================  ==========  =================  =====  ======  =====

``F_max``: ``max_force_N`` (default the scenario's ``options.saturation_N``, else 10 N), per axis
(the guide's force controller clips each axis at its 10 N limit). The roll-rate command turns the
needle base by ``omega T`` over the control period ``T`` (the servo's set-point moves by that at
the period's start; the servo runs at ``w_max``, so it covers the turn within the period):
``omega = 0`` holds the bevel, a constant ``omega`` spins it (duty-cycled steering), any roll angle
is reached. ``w_max``: ``max_roll_rate_deg_s`` (default :data:`DEFAULT_MAX_ROLL_RATE_DEG_S`, 180
deg/s: a half-turn in 1 s, 5 mm of insertion at 5 mm/s); the benches' rotation servo runs at it
(``bench_options["rotation_speed_deg_s"]``, at least ``w_max``). Out-of-bounds actions are clipped
(``info["action_clipped"]``); NaN, infinite or wrongly shaped ones raise ``ValueError``.

Observation space (``observation_mode="vector"``, the default: ``Box(14,)``, float64; measured, with
sensor noise, the same sensor chain on both engines, :meth:`BenchBackend.measurement_3d
<needlesim.envs.backends.BenchBackend.measurement_3d>`; normalized rows are the physical reading
over the row's scale, offset 0; a reading beyond its range reads the range's end,
``info["observation_clipped"]``)

===  ==========================================================  ==========  =============  =======  =====
row  observation                                                 normalized  physical       scale    unit
===  ==========================================================  ==========  =============  =======  =====
0    insertion depth (stage encoder)                             0 .. 1      0 .. d_final   d_final  mm
1    ultrasound tip ``x``, newest frame with the needle (held)   -1 .. 1     -4 .. 4        4        mm
2    ultrasound tip ``y``, same frame                            -1 .. 1     -16 .. 16      16       mm
3    age of that frame                                           0 .. 1      0 .. 1         1        s
4    base force ``F_bx`` at the chuck                            -1 .. 1     -F_fs .. F_fs  F_fs     N
5    base force ``F_by``                                         -1 .. 1     -F_fs .. F_fs  F_fs     N
6    base moment ``M_bx`` (clamp moment of the ``x`` loads)      -1 .. 1     -M_fs .. M_fs  M_fs     N m
7    base moment ``M_by``                                        -1 .. 1     -M_fs .. M_fs  M_fs     N m
8    measured guide force ``x``                                  -1 .. 1     -F_fs .. F_fs  F_fs     N
9    measured guide force ``y``                                  -1 .. 1     -F_fs .. F_fs  F_fs     N
10   bevel direction ``x`` of the encoder's angle, ``-sin phi``  -1 .. 1     -1 .. 1        1        -
11   bevel direction ``y``, ``cos phi``                          -1 .. 1     -1 .. 1        1        -
12   target ``x*``                                               -1 .. 1     -4 .. 4        4        mm
13   target ``y*``                                               -1 .. 1     -16 .. 16      16       mm
===  ==========================================================  ==========  =============  =======  =====

``d_final``, ``F_fs = 2 max(F_max, 10 N)``, ``M_fs = F_fs x 0.05 m``, the 1 s frame age and the
16 mm of ``y`` are the planar env's (its module docstring says why); 4 mm is half the image's
``x`` field. With the defaults (ch6/control4, 10 N): d_final = 140 mm, F_fs = 20 N, M_fs = 1 N m.
``observation_mode="image"`` and ``"both"``: the newest transverse slice (``Box(R, C, 1)``, uint8,
rows along ``x``, columns along ``y``: the needle's cross-section at ``(x, y)``), as in the planar
env; the target is then only in the vector (``"both"``).

Reward, each term in ``info``, ``reward == reward_line + reward_target + reward_rotation +
reward_force + reward_obstacle`` (summed in that order); ``u`` the true tip ``(x, y)``, ``dd`` the
depth advanced in the step [mm]:

* ``reward_line = -line_weight * |u - r(d)| * dd``: distance [mm] from the straight line ``r(d) =
  (x*, y*) d / d_final`` from the entry point to the target (shaping; sums to about the area
  between the tip's path and that line, mm^2);
* ``reward_target = -target_weight * e`` at the last step only: ``e`` = ``target_error_mm``, the 3D
  distance [mm] from the tip to the target ``(x*, y*, d_final)``;
* ``reward_rotation = -rotation_weight * |omega T| / 180``: per half-turn turned (tissue trauma);
* ``reward_force = -force_weight * |F_l|^2 * dd`` [N^2 mm];
* ``reward_obstacle = -obstacle_weight * max(0, -clearance) * dd``: the needle inside an obstacle
  (``clearance``: ``min_obstacle_clearance_mm`` now, below), 0 without obstacles.

Obstacles (``obstacles``: None, the scenario's own ``[[obstacles]]``; or a sequence of dicts with
the keys of a scenario's ``[[obstacles]]``, cylinders and boxes, :class:`needlesim.scenario.Obstacle`,
checked as a scenario's are) in the template coordinates of :mod:`needlesim.conventions`: ``x``,
``y`` from the needle's unbent axis, ``depth`` below the tissue surface [mm]. Measurement objects:
the needle passes through them (on the sim as well; no force), the env reports how close it came,
as a scenario run does (:mod:`needlesim.obstacles`): ``min_obstacle_clearance_mm``, the smallest
over the obstacles of the distance from the needle's surface (its true centreline,
:meth:`BenchBackend.centreline_mm <needlesim.envs.backends.BenchBackend.centreline_mm>`, and its
radius) to the obstacle's, minus the obstacle's ``clearance_mm``; negative inside the margin or
colliding. The obstacles are fixed per env (not observed).

``info``: the reward terms; ground truth (here only): ``tip_xy_mm``, ``tip_depth_mm``, ``bevel_xy``
(the bevel direction at the tip; on the sim it lags the encoder by the torsion),
``lateral_force_N`` (applied ``(x, y)``), ``roll_deg`` (the rotation encoder), ``time_s``,
``target_xy_mm``, ``min_obstacle_clearance_mm`` (with obstacles; now); ``action_clipped``,
``observation_clipped``; at reset the base env's reset info (less ``inputs``) and ``target_depth_mm``,
``max_roll_rate_deg_s``, ``obstacles``; at the last step ``final``: ``target_error_mm``,
``lateral_error_mm`` (in the transverse plane), ``tip_final_xy_mm``, ``target_xy_mm``,
``roll_turned_deg`` (total ``|omega T|``), ``peak_abs_force_N`` (largest ``|F_l|`` commanded) and,
with obstacles, ``min_obstacle_clearance_mm`` (over the episode).

Rendering: ``"rgb_array"`` on the sim as the planar env (the testbed's MuJoCo cameras); on the
model engine two side views, ``y`` (top half) and ``x`` (bottom half) against the depth: the true
shape, the straight line to the target, the target (blue), the true tip (red), the measured tip
(green), obstacle centres (orange). ``"rerun"``: as the planar env, the needle in both axes.

Same seed, same episode, bit for bit (tissue, noise, target from the seeded ``np_random``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from needlesim import validation
from needlesim.conventions import bevel_direction
from needlesim.envs.backends import DEFAULT_ENGINE
from needlesim.envs.needle_steering import (
    DEFAULT_SCENARIO,
    GUIDE_FORCE_LIMIT_N,
    MOMENT_ARM_M,
    TIP_AGE_RANGE_S,
    TIP_RANGE_MM,
    NeedleSteeringEnv,
)
from needlesim.obstacles import polyline_distance_mm, solid
from needlesim.scenario import Scenario, load_scenario, parse_obstacles
from needlesim.sensor_chain import ULTRASOUND_FIELD_MM

TIP_X_RANGE_MM = ULTRASOUND_FIELD_MM[0] / 2.0
"""Half the transverse image's field along ``x`` (the beam) [mm]: the tip-``x`` and target-``x``
rows' range and scale."""

TIP_Y_RANGE_MM = TIP_RANGE_MM
"""The tip-``y`` and target-``y`` rows' range and scale [mm] (the planar env's 16 mm)."""

DEFAULT_TARGET_X_RANGE_MM = (-3.0, 3.0)
DEFAULT_TARGET_Y_RANGE_MM = (-10.0, 10.0)
"""Default target ranges [mm] (module docstring)."""

DEFAULT_MAX_ROLL_RATE_DEG_S = 180.0
"""Default roll-rate limit ``w_max`` [deg/s] (module docstring)."""

ACTIONS = ("guide_force_x_N", "guide_force_y_N", "roll_rate_deg_s")
"""Action rows (module docstring)."""

OBSERVATIONS = ("depth_mm", "tip_x_mm", "tip_y_mm", "tip_age_s", "base_force_x_N", "base_force_y_N",
                "base_moment_x_Nm", "base_moment_y_Nm", "guide_force_x_N", "guide_force_y_N",
                "bevel_x", "bevel_y", "target_x_mm", "target_y_mm")
"""Observation rows (module docstring)."""

REWARD_TERMS = ("reward_line", "reward_target", "reward_rotation", "reward_force", "reward_obstacle")
"""The reward terms, in summation order."""

PLANAR_ARGUMENTS = ("inputs", "deflection_weight", "area_weight")
"""Arguments of the planar env that this one has not (its terms and inputs replace them)."""


# ------------------------------------------------------------------------------ arguments


def _range(name: str, value, limit: float) -> tuple[float, float]:
    """``value`` as a (low, high) pair of finite numbers within ``[-limit, limit]``."""
    pair = validation.finite(name, value)
    if pair.shape != (2,) or not -limit <= pair[0] <= pair[1] <= limit:
        raise ValueError(f"{name} must be (low, high) with {-limit:g} <= low <= high <= {limit:g} mm "
                         f"(the tracker's view), got {value!r}")
    return float(pair[0]), float(pair[1])


# ------------------------------------------------------------------------------ the env


class NeedleSteering3DEnv(NeedleSteeringEnv):
    """Needle steering in both lateral axes to a target at the final depth (module docstring for
    spaces, reward, obstacles and info).

    Keyword arguments: those of :class:`~needlesim.envs.needle_steering.NeedleSteeringEnv` but
    ``inputs``, ``deflection_weight`` and ``area_weight`` (``scenario``, ``engine``,
    ``control_period_s``, ``max_force_N``, ``randomize``, ``randomization``, ``sensor_noise``,
    ``bench_options``, the units, ``observation_mode``, the rendering arguments); and
    ``max_roll_rate_deg_s`` (> 0, deg/s), ``target_x_range_mm``, ``target_y_range_mm`` ((low, high)
    [mm] within +-4 and +-16 mm), ``obstacles`` (module docstring), the reward weights
    ``line_weight`` [1/mm^2], ``target_weight`` [1/mm], ``rotation_weight`` [per half-turn],
    ``force_weight`` [1/(N^2 mm)], ``obstacle_weight`` [1/mm^2] (>= 0).
    """

    def __init__(self, scenario: str | Path | Scenario = DEFAULT_SCENARIO, *, engine: str = DEFAULT_ENGINE,
                 max_roll_rate_deg_s: float = DEFAULT_MAX_ROLL_RATE_DEG_S,
                 target_x_range_mm=DEFAULT_TARGET_X_RANGE_MM, target_y_range_mm=DEFAULT_TARGET_Y_RANGE_MM,
                 obstacles=None, line_weight: float = 0.1, target_weight: float = 10.0,
                 rotation_weight: float = 0.1, force_weight: float = 0.01, obstacle_weight: float = 10.0,
                 **kwargs):
        planar = sorted(set(kwargs) & set(PLANAR_ARGUMENTS))
        if planar:
            raise ValueError(f"{', '.join(planar)}: not arguments of the 3D env (module docstring)")
        self.max_roll_rate_deg_s = float(validation.positive("max_roll_rate_deg_s", max_roll_rate_deg_s))
        self.target_x_range_mm = _range("target_x_range_mm", target_x_range_mm, TIP_X_RANGE_MM)
        self.target_y_range_mm = _range("target_y_range_mm", target_y_range_mm, TIP_Y_RANGE_MM)
        nominal = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        self.obstacles = nominal.obstacles if obstacles is None else parse_obstacles(obstacles)
        """The obstacles (:class:`needlesim.scenario.Obstacle`, module docstring)."""
        self.obstacle_names = tuple(o.name for o in self.obstacles)
        self._solids = [(solid(o), o.clearance_mm) for o in self.obstacles]
        self._needle_radius_mm = 0.5 * nominal.needle.outer_diameter_mm
        weights = {name: float(validation.nonnegative(name, value)) for name, value in (
            ("line_weight", line_weight), ("target_weight", target_weight), ("rotation_weight", rotation_weight),
            ("force_weight", force_weight), ("obstacle_weight", obstacle_weight))}
        self._target = np.zeros(2)
        self._clearance_now = None
        super().__init__(scenario, engine=engine, deflection_weight=0.0, area_weight=0.0, rotation_weight=0.0,
                         force_weight=0.0, **kwargs)
        self.weights = weights

    # ------------------------------------------------------------------------------- API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        rest, fixed = options, None
        if isinstance(options, Mapping) and "target_xy_mm" in options:
            rest = dict(options)
            fixed = validation.finite("options['target_xy_mm']", rest.pop("target_xy_mm"))
            limits = (TIP_X_RANGE_MM, TIP_Y_RANGE_MM)
            if fixed.shape != (2,) or np.any(np.abs(fixed) > limits):
                raise ValueError(f"options['target_xy_mm'] must be (x, y) with |x| <= {limits[0]:g} and "
                                 f"|y| <= {limits[1]:g} mm, got {options['target_xy_mm']!r}")
            rest = rest or None
        observation, info = super().reset(seed=seed, options=rest)
        # always drawn, so that fixing it changes nothing else
        drawn = np.array([self.np_random.uniform(*self.target_x_range_mm),
                          self.np_random.uniform(*self.target_y_range_mm)])
        self._target = drawn if fixed is None else np.array(fixed, dtype=float)
        self._roll_turned = 0.0
        self._min_clearance = math.inf
        self._clearance_now = None
        observation, info["observation_clipped"] = self._observation()
        del info["inputs"]   # the planar variants' inputs; the action rows are ACTIONS here
        info.update(self._truth_info(), target_depth_mm=float(self._backend.step_depths_mm[-1]),
                    max_roll_rate_deg_s=self.max_roll_rate_deg_s, obstacles=[dataclasses.asdict(o) for o in self.obstacles])
        return observation, info

    reward_terms = REWARD_TERMS

    def step(self, action):
        self._require_running()
        values, clipped = self._clip_action(action)
        fx, fy, rate = (self.action_offset + self.action_scale * values).tolist()
        roll = rate * self.control_period_s
        start = self._backend.measurement().depth_mm
        self._backend.step((fx, fy), False, roll_deg=roll)
        self._roll_turned += abs(roll)
        self._peak_force = max(self._peak_force, math.hypot(fx, fy))
        advanced = self._backend.measurement().depth_mm - start
        truth = self._backend.truth_3d()
        final_depth = float(self._backend.step_depths_mm[-1])
        line = self._target * min(max(truth.tip_depth_mm, 0.0), final_depth) / final_depth
        w = self.weights
        terms = {
            "reward_line": -w["line_weight"] * math.dist(truth.tip_xy_mm, line) * advanced,
            "reward_target": 0.0,
            "reward_rotation": -w["rotation_weight"] * abs(roll) / 180.0,
            "reward_force": -w["force_weight"] * (fx * fx + fy * fy) * advanced,
            "reward_obstacle": 0.0,
        }
        info = {"action_clipped": clipped}
        if self._solids:
            clearance = self._clearance()
            self._min_clearance = min(self._min_clearance, clearance)
            terms["reward_obstacle"] = -w["obstacle_weight"] * max(0.0, -clearance) * advanced
        terminated = self._backend.done
        observation, info["observation_clipped"] = self._observation()
        info.update(self._truth_info())
        if terminated:
            final = self.final_metrics()
            terms["reward_target"] = -w["target_weight"] * final["target_error_mm"]
            info["final"] = final
        return self._finish_step(observation, terms, terminated, info)

    def final_metrics(self) -> dict:
        """Metrics of the needle now (meant for the final depth; module docstring, ``final``)."""
        truth = self._backend.truth_3d()
        dx, dy = np.subtract(truth.tip_xy_mm, self._target)
        dz = truth.tip_depth_mm - float(self._backend.step_depths_mm[-1])
        metrics = {"target_error_mm": math.sqrt(dx * dx + dy * dy + dz * dz), "lateral_error_mm": math.hypot(dx, dy),
                   "tip_final_xy_mm": np.array(truth.tip_xy_mm), "target_xy_mm": self._target.copy(),
                   "roll_turned_deg": self._roll_turned, "peak_abs_force_N": self._peak_force}
        if self._solids:
            metrics["min_obstacle_clearance_mm"] = min(self._min_clearance, self._clearance())
        return metrics

    def action_from_command(self, lateral_force_N, roll_rate_deg_s: float = 0.0) -> np.ndarray:
        """The action, in ``action_units``, for a guide force ``(x, y)`` [N] (a scalar: ``y``) and a
        roll rate [deg/s]."""
        force = np.broadcast_to(np.asarray(lateral_force_N, dtype=float), (2,)) if np.ndim(lateral_force_N) \
            else np.array([0.0, float(lateral_force_N)])
        physical = np.array([force[0], force[1], float(roll_rate_deg_s)])
        return ((physical - self.action_offset) / self.action_scale).astype(np.float32)

    # ------------------------------------------------------------------------------- hooks
    def _bench_options(self, engine: str, bench_options):
        """The engine's bench options: ``bench_options`` with the rotation servo at ``w_max`` (at
        least), both lateral axes on the model engine."""
        if bench_options is not None and not isinstance(bench_options, dict):
            return bench_options  # the backend names it
        options = dict(bench_options or {})
        if engine == "model" and options.get("planar", False):
            raise ValueError("bench_options: the 3D env runs the model bench in both axes, not planar=True")
        speed = options.setdefault("rotation_speed_deg_s", self.max_roll_rate_deg_s)
        if not isinstance(speed, (int, float)) or speed < self.max_roll_rate_deg_s:
            raise ValueError(f"bench_options['rotation_speed_deg_s'] must be >= max_roll_rate_deg_s "
                             f"{self.max_roll_rate_deg_s:g} deg/s, got {speed!r}")
        return options

    def _action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        high = np.array([self.max_force_N, self.max_force_N, self.max_roll_rate_deg_s])
        return -high, high

    def _action_names(self) -> tuple[str, ...]:
        return ACTIONS

    def _observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        force_N = 2.0 * max(self.max_force_N, GUIDE_FORCE_LIMIT_N)
        moment_Nm = force_N * MOMENT_ARM_M
        full_scale = np.array([float(self._backend.step_depths_mm[-1]), TIP_X_RANGE_MM, TIP_Y_RANGE_MM,
                               TIP_AGE_RANGE_S, force_N, force_N, moment_Nm, moment_Nm, force_N, force_N,
                               1.0, 1.0, TIP_X_RANGE_MM, TIP_Y_RANGE_MM])
        return full_scale, np.isin(OBSERVATIONS, ("depth_mm", "tip_age_s"))

    def _reading(self) -> np.ndarray:
        m = self._backend.measurement_3d()
        bevel = bevel_direction(m.rotation_deg)
        return np.array([m.depth_mm, *m.tip_xy_mm, m.tip_age_s, *m.base_force_N, *m.base_moment_Nm,
                         *m.guide_force_N, *bevel, *self._target], dtype=np.float64)

    def _truth_info(self) -> dict:
        truth = self._backend.truth_3d()
        info = {"tip_xy_mm": np.array(truth.tip_xy_mm), "tip_depth_mm": truth.tip_depth_mm,
                "bevel_xy": np.array(truth.bevel_xy), "lateral_force_N": np.array(truth.lateral_force_N),
                "roll_deg": self._backend.measurement_3d().rotation_deg, "time_s": truth.time_s,
                "target_xy_mm": self._target.copy()}
        if self._solids:
            info["min_obstacle_clearance_mm"] = self._clearance()
        return info

    def _clearance(self) -> float:
        """``min_obstacle_clearance_mm`` now (module docstring; once per step)."""
        time_s = self._backend.time_s
        if self._clearance_now is None or self._clearance_now[0] != time_s:
            points = self._backend.centreline_mm()
            self._clearance_now = (time_s, min(polyline_distance_mm(shape, points) - self._needle_radius_mm - margin
                                               for shape, margin in self._solids))
        return self._clearance_now[1]

    # ------------------------------------------------------------------------------- rendering
    def _image(self) -> np.ndarray:
        image = np.full((self.height, self.width, 3), 255, dtype=np.uint8)
        c = self._episode.template_to_tissue_mm
        points = self._backend.centreline_mm()
        z = points[:, 2] + c
        measured, truth = self._backend.measurement_3d(), self._backend.truth_3d()
        final_depth = float(self._backend.step_depths_mm[-1])
        line_z = np.linspace(c, c + final_depth, 200)
        half = self.height // 2
        for axis, view in ((1, image[:half]), (0, image[half:])):           # y on top, x below
            marks = [(c + o.center_mm[2], o.center_mm[axis], (230, 140, 20)) for o in self.obstacles]
            marks += [(c + final_depth, self._target[axis], (40, 60, 220)),
                      (c + truth.tip_depth_mm, truth.tip_xy_mm[axis], (220, 30, 30)),
                      (c + measured.depth_mm, measured.tip_xy_mm[axis], (30, 170, 30))]
            self._side_view(view, z, points[:, axis], marks,
                            (line_z, self._target[axis] * (line_z - c) / final_depth))
        image[half, :] = (60, 60, 60)
        return image

    def _record(self) -> None:
        measured, truth = self._backend.measurement_3d(), self._backend.truth_3d()
        c = self._episode.template_to_tissue_mm
        points = self._backend.centreline_mm()
        needle = np.column_stack((points[:, 0], points[:, 1], points[:, 2] + c))
        z_guide = self._episode.guide_mm
        guide = (float(np.interp(z_guide, needle[:, 2], needle[:, 0])),
                 float(np.interp(z_guide, needle[:, 2], needle[:, 1])), z_guide)
        self._recorder.log_frame(truth.time_s, measured.depth_mm, needle, guide_mm=guide,
                                 bevel_direction=(*truth.bevel_xy, 0.0), force=self._backend.done)
        self._recorder.log_scalars(truth.time_s, measured.depth_mm, {
            "tip_x_mm/truth": truth.tip_xy_mm[0], "tip_x_mm/ultrasound": measured.tip_xy_mm[0],
            "tip_y_mm/truth": truth.tip_xy_mm[1], "tip_y_mm/ultrasound": measured.tip_xy_mm[1],
            "tip_x_mm/target": self._target[0], "tip_y_mm/target": self._target[1],
            "guide_force_x_N/applied": truth.lateral_force_N[0], "guide_force_y_N/applied": truth.lateral_force_N[1],
            "guide_force_x_N/measured": measured.guide_force_N[0],
            "guide_force_y_N/measured": measured.guide_force_N[1],
            "roll_deg/encoder": measured.rotation_deg})
