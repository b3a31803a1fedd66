"""Gymnasium environment: steer a bevel-tip needle along a straight line with the guide and rotations.

One episode is one insertion of the template bench (thesis Section 2.2, Chapters 5 to 7) from the
scenario's pre-insertion to its final depth at its speed; each step is one control period
(``control_period_s``, default 0.1 s of simulated time, 0.5 mm at 5 mm/s; the last step ends
exactly at the final depth, then ``terminated`` is True). The engine (:mod:`needlesim.envs.backends`)
is the MuJoCo testbed (``engine="sim"``, the default) or the energy-model bench (``engine="model"``,
several times faster), behind one bench interface (:mod:`needlesim.bench`) with one sensor chain
and one guide controller, so every observation row means the same on both; ``bench_options``
passes keyword arguments of the engine's bench (``{"n_segments": 20}`` for the testbed). What
still differs between the engines is their needles' physics (:mod:`needlesim.model_bench`); on the
model engine these envs run the bench in the steering plane by default (:data:`PLANAR_MODEL_BENCH`,
the thesis's model: the bevel's in-plane force only), ``bench_options={"planar": False}`` in both
axes (as the sim, whose needle a half-turn also pushes out of the plane; the 3D env,
:mod:`needlesim.envs.needle_steering_3d`, steers there). Axes,
signs and units: :mod:`needlesim.conventions` (+y: where the bevel first pushes; a force toward -y, as the thesis's
F_l < 0, corrects an unsteered needle).

Variants (``inputs``): ``NeedleSteering-v0`` both inputs, ``NeedleSteeringLateral-v0`` lateral
force only, ``NeedleSteeringRotation-v0`` rotation only (Table 6.3 control scenarios 4, 3, 2).

Units (``action_units``, ``observation_units``): ``"normalized"`` (default) or ``"physical"``.
Either way the relation is ``physical = offset + scale * value`` per row, with the env's
``action_scale``, ``action_offset``, ``observation_scale``, ``observation_offset`` (float64 arrays,
also in the reset ``info``; :class:`needlesim.controllers.base.Controller` converts through them, so
a controller works with either convention).

Action space (``Box``, float32; the variants keep the rows of their inputs, in this order)

===  ==============================================  ========  ==========  ===============  =====  ======  ====
row  action                                          ctrl      normalized  physical         scale  offset  unit
===  ==============================================  ========  ==========  ===============  =====  ======  ====
0    guide force command F_l, held for the period    lateral   -1 .. 1     -F_max .. F_max  F_max  0       N
1    180-degree rotation request (module text)       rotation  -1 .. 1     0 .. 1           0.5    0.5     -
===  ==============================================  ========  ==========  ===============  =====  ======  ====

``F_max`` is ``max_force_N`` (default: the scenario's ``options.saturation_N``, else 10 N,
Section 6.4). The rotation is edge-triggered: a rotation happens when the request rises (from
no request at the previous step; a request held high rotates once). A request is a normalized
value > 0 (so the all-zero action is "no force, no rotation") or a physical value >= 0.5; the
built-in controllers send -1 / +1 (normalized) or 0 / 1 (physical). Out-of-bounds actions are
clipped to the box (``info["action_clipped"]``); NaN, infinite or wrongly shaped actions raise
``ValueError``, and the state is left untouched.

Observation space (``observation_mode="vector"``, the default: ``Box`` of 8, float64; measured, with sensor noise,
:mod:`needlesim.envs.backends`; the same sensor chain on both engines).
Normalized rows are the physical reading divided by the row's scale (offset 0). A reading beyond
its range reads the range's end, as a saturated sensor does (``info["observation_clipped"]``).

===  =============================================================  ==========  =============  ==========  =====
row  observation                                                    normalized  physical       scale       unit
===  =============================================================  ==========  =============  ==========  =====
0    insertion depth (stage encoder)                                0 .. 1      0 .. d_final   d_final     mm
1    ultrasound tip deflection, newest frame (20 Hz, held)          -1 .. 1     -16 .. 16      16          mm
2    age of that frame                                              0 .. 1      0 .. 1         1           s
3    base force F_b at the chuck                                    -1 .. 1     -F_fs .. F_fs  F_fs        N
4    base moment M_b at the chuck                                   -1 .. 1     -M_fs .. M_fs  M_fs        N m
5    measured guide force                                           -1 .. 1     -F_fs .. F_fs  F_fs        N
6    bevel orientation: cosine of the rotation encoder's angle      -1 .. 1     -1 .. 1        1           -
7    rotations used                                                 0 .. 1      0 .. R_max     R_max       -
===  =============================================================  ==========  =============  ==========  =====

``d_final``: the scenario's final depth (mm). 16 mm (:data:`TIP_RANGE_MM`): half the width of
the sim's ultrasound image (``needlesim.sensor_chain.ULTRASOUND_FIELD_MM``), beyond which the probe
does not see the needle. 1 s (:data:`TIP_AGE_RANGE_S`): a
frame is 0 to 0.05 s old while the tracker follows the needle (the sim's oldest in random-action
episodes: 0.15 s). ``F_fs = 2 max(F_max, 10 N)`` (:data:`GUIDE_FORCE_LIMIT_N`, the guide's force
limit): the guide reading is the applied force plus noise; the chuck carries only what passes the
template (peaks measured over sim episodes of random +-10 N pushing: 10.4 N guide, 4.0 N base force
and 0.02 N m base moment; on the model bench, whose template is rigid, the base rows are noise).
``M_fs = F_fs x 0.05 m`` (:data:`MOMENT_ARM_M`, a bound on the lever of those loads about the
template; the guide sits 27 mm from it by default). ``R_max = ceil(n / 2)`` for the episode's
``n`` steps: the edge-triggered request rotates at most every other step. With the defaults
(ch6/control4, 10 N, 0.1 s): d_final = 140 mm, F_fs = 20 N, M_fs = 1 N m, R_max = 135.

Observation modes (``observation_mode``, :data:`OBSERVATION_MODES`): ``"vector"`` the ``Box`` of 8
above; ``"image"`` the newest ultrasound frame's image; ``"both"`` a ``Dict`` of the two.

========  ===================================  =================================  =========  ====
mode      observation                          space                              range      unit
========  ===================================  =================================  =========  ====
vector    the sensor rows above                ``Box(8,)``, float64               above      above
image     newest ultrasound slice image        ``Box(R, C, 1)``, uint8            0 .. 255   -
both      ``{"vector": ..., "image": ...}``    ``Dict`` of those two              as above   -
========  ===================================  =================================  =========  ====

The image is the probe's transverse slice (:mod:`needlesim.ultrasound`: rows ``R`` along ``x``, the
beam, row 0 nearest the probe face; columns ``C`` along ``+y``, the steering plane; centred on the
insertion axis; pixel centres and mm through the bench's ``ultrasound_geometry``,
:class:`~needlesim.ultrasound.ImageGeometry` ``pixel_of`` / ``mm_of``), from the
same sensor chain on both engines: the chain's float ``[0, 1]`` image times 255, rounded, one
channel (125 x 500 x 1 with the scenarios' 0.064 mm pixels and the 8 x 32 mm field,
``needlesim.sensor_chain.ULTRASOUND_FIELD_MM``). uint8 and a channel axis are what
stable-baselines3's ``CnnPolicy`` (and ``MultiInputPolicy`` for ``"both"``) take as an image
without options (it transposes to channels-first and divides by 255 itself); 8 bits are also what a
scanner's video output carries. It is the newest frame (20 Hz, held between frames) whether or not
the tracker found the needle in it; the vector's rows 1 and 2 say what the tracker made of it. The
image is rendered only in these modes, on the frame's first access; ``"vector"`` never touches it
(measured over default episodes: 0.08 ms a step for the image, half rendering and half the
conversion; a step costs 0.98 instead of 0.82 ms on the model engine, 4.70 instead of 4.64 ms on the
sim). ``observation_units`` applies to the vector only, and
``info["observation_clipped"]`` is about the vector's rows in every mode (the image's 0 .. 255 is
the chain's whole 0 .. 1 range).

Reward (the thesis's objective: the needle on the straight line ``y = 0``; Sections 6.4, 7.1.1),
each term in ``info`` and ``reward == reward_deflection + reward_area + reward_rotation +
reward_force`` (summed in that order):

* ``reward_deflection = -deflection_weight * |u_tip| * dd``: true tip deflection [mm] times the
  depth advanced [mm] (the episode sums to about the area under ``|u_tip(d)|``, mm^2);
* ``reward_area = -area_weight * A`` at the last step only: ``A`` [mm^2] the area between the final
  needle shape and the line over the inserted part (``needlesim.results.shape_metrics``);
* ``reward_rotation = -rotation_weight`` per rotation (tissue trauma);
* ``reward_force = -force_weight * F_l^2 * dd`` [N^2 mm].

``info`` (ground truth lives only here): the reward terms; ``tip_mm``, ``bevel_sign`` (applied,
ramped), ``lateral_force_N`` (applied), ``time_s``; ``rotated``, ``action_clipped``,
``observation_clipped`` (also at reset); at reset ``tissue`` (the episode's
:class:`~needlesim.envs.randomization.EpisodeParams`) and the bench facts a controller may use
(``control_period_s``, ``speed_mm_s``, ``pre_insertion_mm``, ``final_depth_mm``,
``step_depths_mm``, ``max_force_N``, ``inputs``, ``rotation_ramp_mm``, ``scenario``, the nominal
:class:`~needlesim.scenario.Scenario`; ``action_units``, ``action_scale``, ``action_offset``,
``observation_units``, ``observation_scale``, ``observation_offset``); at the last step ``final``:
``tip_final_mm``, ``area_mm2``, ``max_abs_shape_mm``, ``rotations``, ``peak_abs_force_N``.

Domain randomization: ``randomize=True`` (or ``reset(options={"randomize": True})``) draws the
tissue per episode from ``randomization`` (:mod:`needlesim.envs.randomization`); ``options`` may
also fix values. Same seed, same episode, bit for bit (parameters and noise come from the seeded
``np_random``).

Rendering: ``"rgb_array"`` returns a uint8 image (``height`` x ``width`` x 3, default 240 x 480).
The sim engine renders a MuJoCo camera of the testbed (``camera_name`` ``"side"``, the default,
or ``"probe"``, or ``camera_id`` 0 or 1, as Gymnasium's MuJoCo envs take them;
:meth:`needlesim.testbed.Testbed.render`, which needs an OpenGL backend: ``MUJOCO_GL=egl``). The
model engine draws a side view (lateral scale exaggerated): template, guide, tissue layers, the
line, the true shape, the true tip (red) and the measured tip (green). ``"rerun"`` writes every step of each episode to its own Rerun file with
:class:`needlesim.recording.NeedleRecorder`: the first to ``rerun_path``, episode ``n`` (from 2) to
``<stem>-<n>.rrd`` beside it (``env.unwrapped.rerun_paths`` lists them; ``rerun_path`` is the
newest); an existing file there is overwritten only if it is a needlesim recording. Without a
``rerun_path`` the files go to a temporary folder (``needlesim-env-*``) made at the first reset, so
an env that never records leaves nothing behind. ``render()`` then returns None.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from needlesim import validation
from needlesim.envs.backends import DEFAULT_ENGINE, make_backend
from needlesim.envs.randomization import Randomization, draw_episode
from needlesim.results import shape_metrics
from needlesim.scenario import Scenario, load_scenario
from needlesim.sensor_chain import image_shape_px

DEFAULT_SCENARIO = "ch6/control4"
"""Section 6.4's case: single-layer phantom (16.24 kPa, F_t 0.29 N), 5 mm pre-insertion, 140 mm at
5 mm/s, 15 mm bevel-sign ramp, 10 N guide limit."""

INPUTS = {"both": ("lateral", "rotation"), "lateral": ("lateral",), "rotation": ("rotation",)}
"""The variants' inputs, in action-row order."""

OBSERVATIONS = ("depth_mm", "tip_mm", "tip_age_s", "base_force_N", "base_moment_Nm",
                "guide_force_N", "bevel_sign", "rotations")
"""Observation rows (module docstring)."""

REWARD_TERMS = ("reward_deflection", "reward_area", "reward_rotation", "reward_force")

OBSERVATION_MODES = ("vector", "image", "both")
"""Values of ``observation_mode`` (module docstring): the sensor rows, the ultrasound image, both."""

UNITS = ("normalized", "physical")
"""Conventions of ``action_units`` and ``observation_units`` (module docstring)."""

ROTATION_THRESHOLD = 0.5
"""A physical rotation row at or above this value is a request (a normalized one: above 0)."""

TIP_RANGE_MM = 16.0
"""Half the width of the sim's ultrasound image (``needlesim.sensor_chain.ULTRASOUND_FIELD_MM``) [mm]:
the tip row's range and scale."""

TIP_AGE_RANGE_S = 1.0
"""The frame-age row's range and scale [s]."""

GUIDE_FORCE_LIMIT_N = 10.0
"""The guide's force limit (``needlesim.scene.GUIDE_MAX_FORCE_N``) [N]; the force rows' scale is
twice the larger of it and ``max_force_N``."""

MOMENT_ARM_M = 0.05
"""Lever [m] bounding the loads' moment about the template: the base-moment row's scale is the
force scale times it."""

PLANAR_MODEL_BENCH = {"planar": True}
"""The model engine's bench options these envs start from (``bench_options`` overrides them): the
steering-plane model (:class:`~needlesim.model_bench.ModelBench` ``planar=True``: the bevel's
in-plane force only, as the thesis's model, and the same episodes as before the model bench ran
both axes); ``bench_options={"planar": False}`` runs both axes (the needle then leaves the plane
during a half-turn, as on the sim)."""

CAMERAS = ("side", "probe")
"""The testbed's cameras (``sim/testbed.xml``), in MuJoCo camera-id order."""


def command_action(lateral_force_N: float, rotate: bool, inputs, scale, offset) -> np.ndarray:
    """The action (float32, the rows of ``inputs``) for a guide force [N] and a rotation request
    in the convention of ``scale`` and ``offset`` (``physical = offset + scale * action``, per
    row; the env's ``action_scale`` and ``action_offset``). A request is the physical 1, no
    request 0 (normalized: +1 and -1)."""
    physical = {"lateral": float(lateral_force_N), "rotation": 1.0 if rotate else 0.0}
    values = np.array([physical[name] for name in inputs])
    return ((values - np.asarray(offset)) / np.asarray(scale)).astype(np.float32)


def ultrasound_image_shape(scenario: Scenario) -> tuple[int, int, int]:
    """Shape (rows, cols, 1) of the image observation: the sensor chain's probe image for the
    scenario's ``[sensors]`` (:func:`needlesim.sensor_chain.image_shape_px`)."""
    return (*image_shape_px(scenario.sensors), 1)


MAX_RENDER_PX = 4096
"""Largest ``width`` and ``height`` of a rendered image [px] (4096 x 4096 x 3 is 50 MB)."""


def _render_size(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 1 <= value <= MAX_RENDER_PX:
        raise ValueError(f"{name} must be an integer within [1, {MAX_RENDER_PX}] px, got {value!r}")
    return int(value)


class NeedleSteeringEnv(gym.Env):
    """Needle steering on the template bench (module docstring for spaces, reward and info).

    Keyword arguments: ``scenario`` (bundled name, TOML path or :class:`Scenario`; default
    :data:`DEFAULT_SCENARIO`), ``inputs`` (``"both"``, ``"lateral"``, ``"rotation"``), ``engine``
    (``"model"`` or ``"sim"``), ``control_period_s`` (> 0), ``max_force_N`` (> 0), the reward weights
    ``deflection_weight`` [1/mm^2], ``area_weight`` [1/mm^2], ``rotation_weight`` [per rotation],
    ``force_weight`` [1/(N^2 mm)] (>= 0), ``randomize``, ``randomization`` (a
    :class:`Randomization` or a dict of its fields), ``sensor_noise`` (True: the scenario's
    ``[sensors]`` noise; False: none), ``bench_options`` (a dict of keyword arguments of the
    engine's bench, :class:`~needlesim.testbed.Testbed` or :class:`~needlesim.model_bench.ModelBench`,
    e.g. ``{"n_segments": 20}`` on the sim),
    ``action_units`` and ``observation_units`` (:data:`UNITS`), ``observation_mode``
    (:data:`OBSERVATION_MODES`), ``render_mode``, ``rerun_path``,
    and for ``"rgb_array"`` the image ``width`` and ``height`` [px] and (sim engine)
    ``camera_name`` (:data:`CAMERAS`) or ``camera_id`` (its index), not both.
    """

    metadata = {"render_modes": ["rgb_array", "rerun"], "render_fps": 10}

    def __init__(self, scenario: str | Path | Scenario = DEFAULT_SCENARIO, *, inputs: str = "both",
                 engine: str = DEFAULT_ENGINE, control_period_s: float = 0.1,
                 max_force_N: float | None = None, deflection_weight: float = 1.0,
                 area_weight: float = 1.0, rotation_weight: float = 10.0,
                 force_weight: float = 0.01, randomize: bool = False, randomization=None,
                 sensor_noise: bool = True, bench_options: dict | None = None,
                 action_units: str = "normalized", observation_units: str = "normalized",
                 observation_mode: str = "vector", render_mode: str | None = None, rerun_path: str | Path | None = None,
                 width: int = 480, height: int = 240, camera_name: str | None = None,
                 camera_id: int | None = None):
        self.scenario = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        self.inputs = INPUTS[validation.one_of("inputs", inputs, set(INPUTS))]
        if max_force_N is None:
            max_force_N = getattr(self.scenario.options, "saturation_N", 10.0)
        self.max_force_N = float(validation.positive("max_force_N", max_force_N))
        self.weights = {name: float(validation.nonnegative(name, value)) for name, value in (
            ("deflection_weight", deflection_weight), ("area_weight", area_weight),
            ("rotation_weight", rotation_weight), ("force_weight", force_weight))}
        validation.one_of("randomize", randomize, {False, True})
        self.randomize = randomize
        self.randomization = Randomization.from_value(randomization)
        if render_mode is not None:
            validation.one_of("render_mode", render_mode, set(self.metadata["render_modes"]))
        self.render_mode = render_mode
        self.engine = engine
        self._backend = make_backend(engine, self.scenario, control_period_s, sensor_noise,
                                     self._bench_options(engine, bench_options))
        self.control_period_s = self._backend.period_s
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.control_period_s}

        self.width, self.height = _render_size("width", width), _render_size("height", height)
        self.camera_name = self._camera(camera_name, camera_id)

        self.action_units = validation.one_of("action_units", action_units, UNITS)
        low, high = self._action_bounds()
        if self.action_units == "normalized":
            self.action_scale, self.action_offset = (high - low) / 2.0, (high + low) / 2.0
        else:
            self.action_scale, self.action_offset = np.ones(low.size), np.zeros(low.size)
        self.action_space = spaces.Box(((low - self.action_offset) / self.action_scale).astype(np.float32),
                                       ((high - self.action_offset) / self.action_scale).astype(np.float32),
                                       dtype=np.float32)

        self.observation_units = validation.one_of("observation_units", observation_units, UNITS)
        full_scale, one_sided = self._observation_bounds()
        self._observation_low = np.where(one_sided, 0.0, -full_scale)
        self._observation_high = full_scale
        self.observation_scale = full_scale if self.observation_units == "normalized" else np.ones(full_scale.size)
        self.observation_offset = np.zeros(full_scale.size)
        vector_space = spaces.Box(self._observation_low / self.observation_scale,
                                  self._observation_high / self.observation_scale, dtype=np.float64)
        self.observation_mode = validation.one_of("observation_mode", observation_mode, OBSERVATION_MODES)
        if self.observation_mode == "vector":
            self.observation_space = vector_space
        else:
            if not self._backend.bench_options.get("ultrasound", True):
                raise ValueError(f"observation_mode={self.observation_mode!r} needs the ultrasound probe, "
                                 f"but bench_options has ultrasound=False")
            image_space = spaces.Box(0, 255, ultrasound_image_shape(self.scenario), dtype=np.uint8)
            self.observation_space = image_space if self.observation_mode == "image" else \
                spaces.Dict({"vector": vector_space, "image": image_space})

        self._recorder = None
        if render_mode == "rerun":
            try:
                from needlesim.recording import NeedleRecorder, check_record_path
            except ImportError as error:
                raise NotImplementedError("render_mode='rerun' needs needlesim.recording "
                                          f"(not importable: {error})") from None
            self._recorder_class = NeedleRecorder
            self.rerun_path = None if rerun_path is None else check_record_path(rerun_path, "rerun_path")
            self.rerun_paths: list[Path] = []
        self._started = False

    # ------------------------------------------------------------------------------- API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        params = draw_episode(self.scenario, self.randomization, self.randomize, self.np_random,
                              options)
        self._backend.reset(params, int(self.np_random.integers(2**63)))
        self._previous_request = False
        self._peak_force = 0.0
        self._started = True
        self._episode = params
        info = {
            "tissue": params.to_info(), "control_period_s": self.control_period_s,
            "speed_mm_s": self._backend.speed_mm_s, "pre_insertion_mm": self._backend.pre_insertion_mm,
            "final_depth_mm": float(self._backend.step_depths_mm[-1]),
            "step_depths_mm": self._backend.step_depths_mm.copy(), "max_force_N": self.max_force_N,
            "inputs": self.inputs, "rotation_ramp_mm": self._backend.ramp_mm, "scenario": self.scenario,
            "action_units": self.action_units, "action_scale": self.action_scale.copy(),
            "action_offset": self.action_offset.copy(), "observation_units": self.observation_units,
            "observation_scale": self.observation_scale.copy(),
            "observation_offset": self.observation_offset.copy(),
            **self._truth_info(),
        }
        observation, info["observation_clipped"] = self._observation()
        if self.render_mode == "rerun":
            self._start_recording()
            self._record()
        return observation, info

    reward_terms = REWARD_TERMS
    """The reward's terms, each in ``info``; the reward is their sum, in this order."""

    def _require_running(self) -> None:
        if not self._started or self._backend.done:
            raise RuntimeError("the episode is over (or was never started, or the env was closed); call reset()")

    def _finish_step(self, observation, terms: dict, terminated: bool, info: dict):
        """The step's return: the reward (the sum of :attr:`reward_terms`), the terms added to
        ``info``, the Rerun frame recorded (and the recording closed at the end)."""
        reward = sum(terms[name] for name in self.reward_terms)
        info.update(terms)
        if self.render_mode == "rerun":
            self._record()
            if terminated:
                self._recorder.close()
        return observation, float(reward), terminated, False, info

    def step(self, action):
        self._require_running()
        force, request, clipped = self._decode(action)
        rotate = request and not self._previous_request
        self._previous_request = request
        start = self._backend.measurement().depth_mm
        self._backend.step(force, rotate)
        self._peak_force = max(self._peak_force, abs(force))
        truth = self._backend.truth()
        advanced = self._backend.measurement().depth_mm - start
        w = self.weights
        terms = {
            "reward_deflection": -w["deflection_weight"] * abs(truth.tip_mm) * advanced,
            "reward_area": 0.0,
            "reward_rotation": -w["rotation_weight"] if rotate else 0.0,
            "reward_force": -w["force_weight"] * force * force * advanced,
        }
        terminated = self._backend.done
        observation, observation_clipped = self._observation()
        info = {"rotated": rotate, "action_clipped": clipped, "observation_clipped": observation_clipped,
                **self._truth_info()}
        if terminated:
            final = self.final_metrics()
            terms["reward_area"] = -w["area_weight"] * final["area_mm2"]
            info["final"] = final
        return self._finish_step(observation, terms, terminated, info)

    def final_metrics(self) -> dict:
        """Metrics of the needle now (meant for the final depth): ``tip_final_mm``, ``area_mm2``,
        ``max_abs_shape_mm`` (true shape over the inserted part), ``rotations``, ``peak_abs_force_N``."""
        z, u = self._backend.shape()
        metrics = shape_metrics(z, u, entry_mm=self._episode.template_to_tissue_mm)
        metrics["rotations"] = self._backend.measurement().rotations
        metrics["peak_abs_force_N"] = self._peak_force
        return metrics

    def action_from_command(self, lateral_force_N: float, rotate: bool) -> np.ndarray:
        """The action of this variant, in its ``action_units``, for a guide force [N] and a
        rotation request (inputs the variant lacks are dropped; :func:`command_action`)."""
        return command_action(lateral_force_N, rotate, self.inputs, self.action_scale, self.action_offset)

    def render(self):
        """``"rgb_array"``: the image of the module docstring (uint8, ``height`` x ``width`` x 3);
        otherwise None."""
        if self.render_mode != "rgb_array":
            return None
        if not self._started:
            raise RuntimeError("render: call reset() first (the env is new or was closed)")
        if self.engine == "sim":
            return self._backend.bench.render(self.camera_name, self.width, self.height)
        return self._image()

    def close(self):
        """Close the recording and free the bench; ``step`` and ``render`` then ask for ``reset()``
        (which starts a new bench)."""
        if self._recorder is not None:
            self._recorder.close()
            self._recorder = None
        self._backend.close()
        self._started = False

    # ------------------------------------------------------------------------------- helpers
    # (the hooks a variant with other spaces overrides: _bench_options, _action_bounds,
    # _observation_bounds, _reading; needlesim.envs.needle_steering_3d)
    def _bench_options(self, engine: str, bench_options):
        """The engine's bench options: ``bench_options`` over :data:`PLANAR_MODEL_BENCH` on the
        model engine (a bad value is left to the backend to name)."""
        if engine == "model" and (bench_options is None or isinstance(bench_options, dict)):
            return {**PLANAR_MODEL_BENCH, **(bench_options or {})}
        return bench_options

    def _action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The action rows' physical (low, high) (module docstring)."""
        rows = [("lateral", "rotation").index(name) for name in self.inputs]
        return np.array([-self.max_force_N, 0.0])[rows], np.array([self.max_force_N, 1.0])[rows]

    def _observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The observation rows' full scales (physical) and which rows are one-sided (0 .. scale;
        the others -scale .. scale), module docstring."""
        force_N = 2.0 * max(self.max_force_N, GUIDE_FORCE_LIMIT_N)
        max_rotations = math.ceil(self._backend.step_depths_mm.size / 2)
        full_scale = np.array([float(self._backend.step_depths_mm[-1]), TIP_RANGE_MM, TIP_AGE_RANGE_S,
                               force_N, force_N * MOMENT_ARM_M, force_N, 1.0, max_rotations])
        return full_scale, np.isin(OBSERVATIONS, ("depth_mm", "tip_age_s", "rotations"))

    def _reading(self) -> np.ndarray:
        """The observation rows' physical readings now (float64)."""
        return np.array(self._backend.measurement(), dtype=np.float64)

    def _clip_action(self, action) -> tuple[np.ndarray, bool]:
        """``action`` checked (ValueError: not finite or wrongly shaped) and clipped to the box:
        (the clipped rows as float64, whether any was clipped)."""
        try:
            values = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"action must be an array of shape {self.action_space.shape}, "
                             f"got {action!r}") from None
        if values.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape} "
                             f"({', '.join(self._action_names())}), got shape {values.shape}")
        if not np.isfinite(values).all():
            raise ValueError(f"action must be finite, got {values.tolist()}")
        low = self.action_space.low.astype(np.float64)
        high = self.action_space.high.astype(np.float64)
        clipped_values = np.minimum(np.maximum(values, low), high)
        return clipped_values, bool((clipped_values != values).any())

    def _action_names(self) -> tuple[str, ...]:
        return self.inputs

    def _camera(self, camera_name, camera_id) -> str:
        """The camera to render from ``camera_name`` or ``camera_id`` (default ``"side"``)."""
        if camera_name is not None and camera_id is not None:
            raise ValueError(f"camera_name, camera_id: give one of them, not both (got {camera_name!r}, {camera_id!r})")
        if camera_id is not None:
            if isinstance(camera_id, bool) or not isinstance(camera_id, (int, np.integer)) \
                    or not 0 <= camera_id < len(CAMERAS):
                raise ValueError(f"camera_id must be an integer in [0, {len(CAMERAS) - 1}] "
                                 f"({', '.join(CAMERAS)}), got {camera_id!r}")
            camera_name = CAMERAS[camera_id]
        camera = validation.one_of("camera_name", "side" if camera_name is None else camera_name, CAMERAS)
        if self.engine == "model" and camera != "side":
            raise ValueError(f"camera_name: engine='model' draws only the 'side' view, got {camera!r}")
        return camera

    def _decode(self, action) -> tuple[float, bool, bool]:
        clipped_values, clipped = self._clip_action(action)
        command = dict(zip(self.inputs, clipped_values.tolist()))
        physical = dict(zip(self.inputs, (self.action_offset + self.action_scale * clipped_values).tolist()))
        if "rotation" not in command:
            request = False
        elif self.action_units == "normalized":
            request = command["rotation"] > 0.0
        else:
            request = command["rotation"] >= ROTATION_THRESHOLD
        return physical.get("lateral", 0.0), request, clipped

    def _observation(self) -> tuple[np.ndarray | dict, bool]:
        """The observation of ``observation_mode`` and whether a vector reading was saturated."""
        vector, clipped = self._vector()
        if self.observation_mode == "vector":
            return vector, clipped
        image = self._ultrasound_image()
        return (image if self.observation_mode == "image" else {"vector": vector, "image": image}), clipped

    def _vector(self) -> tuple[np.ndarray, bool]:
        """The sensor rows in ``observation_units`` (readings saturated at their ranges) and
        whether a reading was saturated."""
        reading = self._reading()
        saturated = np.minimum(np.maximum(reading, self._observation_low), self._observation_high)
        clipped = bool((saturated != reading).any())
        return (saturated - self.observation_offset) / self.observation_scale, clipped

    def _ultrasound_image(self) -> np.ndarray:
        """The newest ultrasound frame's image as uint8 (rows, cols, 1), 255 the chain's 1.0
        (module docstring; the frame renders its image once, on this first access)."""
        return np.rint(self._backend.bench.ultrasound.image * np.float32(255.0)).astype(np.uint8)[:, :, np.newaxis]

    def _truth_info(self) -> dict:
        truth = self._backend.truth()
        return {"tip_mm": truth.tip_mm, "bevel_sign": truth.bevel_sign,
                "lateral_force_N": truth.lateral_force_N, "time_s": truth.time_s}

    # ------------------------------------------------------------------------------- rendering
    def _image(self) -> np.ndarray:
        image = np.full((self.height, self.width, 3), 255, dtype=np.uint8)
        z, u = self._backend.shape(0.5)
        measured = self._backend.measurement()
        at = self._episode.template_to_tissue_mm + measured.depth_mm
        self._side_view(image, z, u, ((at, self._backend.truth().tip_mm, (220, 30, 30)),
                                      (at, measured.tip_mm, (30, 170, 30))))
        return image

    def _side_view(self, image: np.ndarray, z_mm, u_mm, marks, line_mm=None) -> None:
        """Draw the model engine's side view into ``image`` (a (rows, cols, 3) uint8 view; the
        lateral scale exaggerated): tissue layers, template, guide, the reference line (``line_mm``:
        ``(z, u)`` points [mm], z from the template; None: the straight line ``u = 0``), the needle
        shape ``(z_mm, u_mm)`` and ``marks``, 7-pixel squares ``(z_mm, u_mm, rgb)``."""
        rows, cols = image.shape[:2]
        c = self._episode.template_to_tissue_mm
        z_span = c + self.scenario.insertion.depth_mm
        u_span = max(10.0, 1.2 * float(np.max(np.abs(u_mm))))
        col_of = lambda z_mm: np.clip(np.round(10 + (cols - 20) * np.asarray(z_mm) / z_span).astype(int), 0, cols - 1)
        row_of = lambda u_mm: np.clip(np.round((rows - 1) / 2 - (rows / 2 - 10) * np.asarray(u_mm) / u_span).astype(int), 0, rows - 1)
        shades = ((250, 225, 225), (225, 245, 225), (225, 230, 250))
        layers = self._episode.layers
        for i, (start, _) in enumerate(layers):
            end = layers[i + 1][0] if i + 1 < len(layers) else self.scenario.insertion.depth_mm
            image[:, col_of(c + start):col_of(c + end) + 1] = shades[i % len(shades)]
        image[:, :col_of(0.0) + 1] = (150, 150, 160)                      # fixed template
        if line_mm is None:
            image[row_of(0.0), :] = (120, 120, 120)                        # the straight line
        else:
            image[row_of(line_mm[1]), col_of(line_mm[0])] = (120, 120, 120)
        guide = col_of(self._episode.guide_mm)
        image[:, max(guide - 1, 0):guide + 2] = (90, 90, 220)              # actuated guide
        cz = col_of(z_mm)
        for offset in (-1, 0, 1):
            image[np.clip(row_of(u_mm) + offset, 0, rows - 1), cz] = (30, 30, 30)
        for z, u, colour in marks:
            r, q = int(row_of(u)), int(col_of(z))
            image[max(r - 3, 0):r + 4, max(q - 3, 0):q + 4] = colour

    def _start_recording(self) -> None:
        from needlesim.recording import check_record_path

        if self._recorder is not None:
            self._recorder.close()
        if not self.rerun_paths:
            first = self.rerun_path or Path(tempfile.mkdtemp(prefix="needlesim-env-")) / "episode.rrd"
            self.rerun_paths.append(first)
        else:
            first = self.rerun_paths[0]
            self.rerun_paths.append(check_record_path(first.with_name(f"{first.stem}-{len(self.rerun_paths) + 1}.rrd"),
                                                      "rerun_path"))
        self.rerun_path = self.rerun_paths[-1]
        self._recorder = self._recorder_class(self.rerun_path, scene_rate_hz=self.metadata["render_fps"])
        c = self._episode.template_to_tissue_mm
        self._recorder.log_scene(tissue_z_mm=(c, c + self.scenario.insertion.depth_mm + 10.0),
                                 layer_starts_mm=[start for start, _ in self._episode.layers],
                                 template_z_mm=0.0)

    def _record(self) -> None:
        measured, truth = self._backend.measurement(), self._backend.truth()
        z, u = self._backend.shape(1.0)
        needle = np.column_stack((np.zeros_like(z), u, z))
        guide = (0.0, float(np.interp(self._episode.guide_mm, z, u)), self._episode.guide_mm)
        time_s = truth.time_s
        self._recorder.log_frame(time_s, measured.depth_mm, needle, guide_mm=guide,
                                 lateral_force_N=truth.lateral_force_N, bevel_sign=measured.bevel_sign,
                                 force=self._backend.done)
        self._recorder.log_scalars(time_s, measured.depth_mm, {
            "tip_mm/truth": truth.tip_mm, "tip_mm/ultrasound": measured.tip_mm,
            "lateral_force_N/commanded": truth.lateral_force_N,
            "base_force_N/measured": measured.base_force_N,
            "base_moment_Nm/measured": measured.base_moment_Nm,
            "bevel_sign/commanded": measured.bevel_sign, "bevel_sign/applied": truth.bevel_sign})
