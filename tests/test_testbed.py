"""Physics gates of the MuJoCo testbed (needlesim.testbed, needlesim.scene).

Every numeric check is against a reference the testbed does not produce: the Euler-Bernoulli
cantilever formula, the finite-element beam on an elastic bed of tests/fe_beam.py, the equilibrium of the
loads the testbed reports, or the commanded set-points. The insertion runs are module fixtures shared
by the gates; the whole file takes about a minute on two cores.
"""

import math

import mujoco
import numpy as np
import pytest

from thesis_physics import THESIS_PHYSICS
from fe_beam import fe_insertion
from needlesim import load_scenario
from needlesim import testbed as testbed_module
from needlesim.scenario import bundled_scenarios
from needlesim.sweep import is_sweep_file
from needlesim.scene import DEFAULT_SEGMENTS, DEFAULT_TIMESTEP_S, GUIDE_CONTACT_N_M, build_scene, scene_path
from needlesim.testbed import SimulationDivergedError

Bench = testbed_module.Testbed  # under its own name pytest would try to collect it

EI = 0.01572            # 18G needle, thesis Section 3.2.2
K_PA = 16.24e3          # Fig. 6.2c compression test, Section 6.3.1
TIP_FORCE_N = 0.29      # Fig. 6.3a
C_M = 0.036             # Section 6.3.1
PRE_M = 0.005
GATE_DEPTHS_MM = np.arange(10.0, 141.0, 10.0)


# ------------------------------------------------------------------------ reference solution

# The gate runs the thesis's Chapter 6 physics (conventions, "Tissue physics"): springs tied to the
# tip's path, the full bevel force from entry; the reference is the same physics.
GATE_PHYSICS = {**THESIS_PHYSICS, "tissue.tip_force_N": 0.29}
"""(0.29 N: the thesis's identified bevel force; the scenario's own is calibrated for the default physics)"""


def fe_insertion_tip(depths_m, *, K, tip_force):
    """Tip deflection [m] per depth of the finite-element reference (tests/fe_beam.py: Hermite
    beam clamped at the template, consistent spring bed over z > c, linear theory) for the gate's
    insertion: pre-inserted 5 mm, no guide, the gate's physics."""
    return fe_insertion(depths_m, 0.0, tip_force, EI_Nm2=EI, layers=[(0.0, K)], tissue_z_m=C_M,
                        pre_insertion_m=PRE_M,
                        path_rule=GATE_PHYSICS["tissue.path_rule"],
                        bevel_length_m=GATE_PHYSICS["needle.bevel_length_mm"] * 1e-3)


@pytest.fixture(scope="module")
def reference_tip_mm():
    depths = np.arange(PRE_M + 0.5e-3, 0.1400001, 0.5e-3)
    tips = fe_insertion_tip(depths, K=K_PA, tip_force=TIP_FORCE_N)
    return np.interp(GATE_DEPTHS_MM, depths * 1e3, tips * 1e3)


def test_fe_reference_against_closed_forms():
    """The reference itself: with K = 0 it is a cantilever, P l^3 / 3 EI (more in test_fe_beam.py)."""
    depth = np.array([0.04])
    tip = fe_insertion_tip(depth, K=0.0, tip_force=0.01)[0]
    length = C_M + depth[0]
    assert tip == pytest.approx(0.01 * length**3 / (3 * EI), rel=1e-4)


def _gate_run(**kwargs) -> np.ndarray:
    testbed = Bench(load_scenario("ch6/scenario1", GATE_PHYSICS), seed=0, **kwargs)
    testbed.release_guide()  # no steering: the Chapter 6 model without the guide
    record = testbed.run().arrays()
    assert testbed.warnings() == {}
    return np.interp(GATE_DEPTHS_MM, record["depth_mm"], record["tip_y_mm"])


@pytest.fixture(scope="module")
def gate_tip_mm():
    return _gate_run()


# ------------------------------------------------------------------------------- the gates


def test_cantilever_in_air_matches_euler_bernoulli():
    """Base-clamped needle in air (K = 0), small tip load normal to the needle: P L^3 / 3 EI."""
    load = 0.02
    scenario = load_scenario("ch3/sec333-tissue1", {"tissue.layers": [{"start_mm": 0.0, "stiffness_kPa": 0.0}],
                                                     "tissue.tip_force_N": load,
                                                     "needle.bevel_length_mm": 0.0})  # full load at rest
    testbed = Bench(scenario, seed=0)
    testbed.step(400)  # 2 s: the needle's lowest mode is damped in well under 0.5 s
    length = scenario.setup.free_length_mm * 1e-3
    expected_mm = load * length**3 / (3 * EI) * 1e3
    assert testbed.tip_mm == pytest.approx(expected_mm, rel=0.01)
    assert testbed.tip_position_mm[2] == pytest.approx(scenario.setup.free_length_mm, abs=0.05)


def test_insertion_on_spring_bed_matches_fe_beam(gate_tip_mm, reference_tip_mm):
    """Chapter 6 physics: template, K = 16.24 kPa, F_t = 0.29 N, c = 36 mm, 140 mm insertion."""
    assert reference_tip_mm[-1] > 10.0  # a real deflection, not a trivially small one
    assert np.max(np.abs(gate_tip_mm - reference_tip_mm)) < 0.5


def test_time_step_halving_moves_final_tip_little(gate_tip_mm):
    halved = _gate_run(timestep_s=0.005)
    assert abs(halved[-1] - gate_tip_mm[-1]) < 0.1


def test_segment_doubling_moves_final_tip_little(gate_tip_mm):
    doubled = _gate_run(n_segments=80)
    assert abs(doubled[-1] - gate_tip_mm[-1]) < 0.1


def test_mass_scaling_does_not_matter(gate_tip_mm):
    heavier = _gate_run(mass_scale=100.0)
    assert abs(heavier[-1] - gate_tip_mm[-1]) < 0.1


# ------------------------------------------------------------------------- scenes, divergence


def test_bundled_scene_file_steps_one_second_without_warnings():
    model = mujoco.MjModel.from_xml_path(str(scene_path()))
    data = mujoco.MjData(model)
    for _ in range(round(1.0 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    assert all(w.number == 0 for w in data.warning)
    assert np.all(np.isfinite(data.qpos))


SCENARIOS = sorted(name for name in bundled_scenarios() if not is_sweep_file(name))


@pytest.mark.parametrize("name", SCENARIOS)
def test_every_bundled_scenario_compiles_and_steps_one_second(name):
    """At the default resolution the stage inserts at the scenario speed; at the scenario's own
    ``[sim]`` resolution (finer for Chapters 4 and 8) the scene also steps without warnings."""
    scenario = load_scenario(name)
    testbed = Bench(scenario, n_segments=DEFAULT_SEGMENTS,
                    timestep_s=DEFAULT_TIMESTEP_S, seed=0)
    testbed.set_depth_command(testbed.depth_mm + 10.0)
    testbed.step(round(1.0 / testbed.model.opt.timestep))  # inserting at the scenario speed
    assert testbed.warnings() == {}
    assert np.isfinite(testbed.tip_mm)
    expected = scenario.insertion.pre_insertion_mm + scenario.insertion.speed_mm_s
    assert testbed.depth_mm == pytest.approx(min(expected, scenario.insertion.pre_insertion_mm + 10.0), abs=0.3)
    own = Bench(scenario, seed=0)
    if own.scene.model.nv != testbed.scene.model.nv or own.model.opt.timestep != testbed.model.opt.timestep:
        own.set_depth_command(own.depth_mm + 10.0)
        own.step(round(1.0 / own.model.opt.timestep))
        assert own.warnings() == {}
        assert np.isfinite(own.tip_mm) and own.depth_mm > scenario.insertion.pre_insertion_mm


def test_nan_injection_raises_naming_step_and_time(tmp_path, monkeypatch, capfd):
    """A NaN force (MuJoCo 4.2 steps on with a finite state and no warning) and a NaN velocity
    (MuJoCo warns and resets the state) both end the run naming the step; MuJoCo's own text goes
    into the message, not into a MUJOCO_LOG.TXT in the working folder or onto stderr."""
    monkeypatch.chdir(tmp_path)
    testbed = Bench(load_scenario("ch6/scenario1"), seed=0)
    testbed.step(3)
    testbed.data.qfrc_applied[5] = np.nan
    with pytest.raises(SimulationDivergedError, match=r"step \d+ \(t = [0-9.]+ s\)") as info:
        testbed.step(5)
    assert isinstance(info.value, RuntimeError)
    testbed.reset(seed=0)
    testbed.step(3)
    testbed.data.qvel[20] = np.nan
    with pytest.raises(SimulationDivergedError, match=r"step 4 .*mjWARN_BADQVEL: Nan, Inf or huge value in QVEL"):
        testbed.step(5)
    assert list(tmp_path.iterdir()) == [] and capfd.readouterr().err == ""


def test_runaway_load_raises_instead_of_returning_garbage():
    testbed = Bench(load_scenario("ch6/scenario1", {"tissue.tip_force_N": 1e6}), seed=0)
    with pytest.raises(SimulationDivergedError, match="off the axis"):
        testbed.step(50)


# ----------------------------------------------------------------------------------- sensors


def _settled(testbed: Bench, depth_mm: float) -> Bench:
    testbed.set_depth_command(depth_mm)
    while testbed.depth_mm < depth_mm - 1e-6:
        testbed.step()
    testbed.step(200)  # hold still: 1 s to equilibrium
    return testbed


def test_base_sensor_is_the_resultant_of_the_true_loads():
    testbed = _settled(Bench(load_scenario("ch3/sec333-tissue1"), seed=0), 40.0)
    loads = testbed.loads
    lateral = loads["tissue_N"] + loads["template_N"] + loads["guide_N"]
    tip = loads["tip_N"][:2]
    z_mm, _ = testbed.shape_mm()
    tip_xy = testbed.tip_position_mm[:2] * 1e-3
    resultant = lateral.sum(axis=0) + tip
    # conventions: M_b = sum (P z) per lateral axis, plus the tip force's axial part on its lever
    moment = (z_mm * 1e-3) @ lateral + tip * z_mm[-1] * 1e-3 - loads["tip_N"][2] * tip_xy
    sensors = testbed.sensors
    assert np.abs(resultant[1]) > 0.05  # the tissue pushes back: a real load
    np.testing.assert_allclose(sensors["base_force_N"][:2], resultant, atol=2e-3 * abs(resultant[1]))
    np.testing.assert_allclose(sensors["base_Mb_Nm"], moment, atol=2e-3 * abs(moment[1]))
    np.testing.assert_allclose(sensors["base_moment_Nm"][:2], [-moment[1], moment[0]], atol=2e-3 * abs(moment[1]))


def test_guide_force_sensor_reads_the_force_on_the_needle_and_tracks_its_set_point():
    testbed = Bench(load_scenario("ch6/scenario1"), seed=0)
    testbed.reset(seed=0)
    testbed.set_guide_force(-1.5)
    testbed.step(400)
    sensors, loads = testbed.sensors, testbed.loads
    # the PID is fed by the noisy sensor (0.02 N per sample): the true force stays within about
    # 0.005 N (std over seeds) of the set-point; 5 of those
    assert sensors["guide_force_N"][1] == pytest.approx(-1.5, abs=0.025)
    np.testing.assert_allclose(loads["guide_N"].sum(axis=0), sensors["guide_force_N"], atol=1e-9)
    # the needle is in equilibrium: every load on it, guide included, sums to zero
    total = sum(loads[k].sum(axis=0) for k in ("tissue_N", "template_N", "guide_N", "clamp_N")) + loads["tip_N"][:2]
    np.testing.assert_allclose(total, 0.0, atol=2e-3)


def test_guide_holds_a_commanded_displacement():
    testbed = Bench(load_scenario("ch6/scenario1"), seed=0)
    testbed.tip_force_enabled = False
    testbed.set_guide_displacement(-1.2)
    testbed.step(400)
    assert testbed.sensors["guide_position_mm"][1] == pytest.approx(-1.2, abs=1e-9)
    z_mm, u_mm = testbed.shape_mm()
    needle_at_guide = np.interp(testbed.scenario.setup.guide_mm, z_mm, u_mm)
    contact_mm = testbed.sensors["guide_force_N"][1] / GUIDE_CONTACT_N_M * 1e3
    assert needle_at_guide == pytest.approx(-1.2 - contact_mm, abs=0.02)


def test_rotation_turns_the_bevel_and_its_force():
    testbed = Bench(load_scenario("ch6/scenario1", {"needle.bevel_length_mm": 0.0,  # full force at rest
                                                    "tissue.tip_force_N": TIP_FORCE_N}), seed=0)
    assert testbed.bevel_direction[1] == pytest.approx(1.0, abs=1e-6)
    testbed.rotate(180.0)
    testbed.step(200)
    assert testbed.sensors["rotation_deg"] == pytest.approx(180.0, abs=0.5)
    assert testbed.bevel_direction[1] < -0.999
    assert testbed.loads["tip_N"][1] == pytest.approx(-TIP_FORCE_N, rel=1e-3)


# -------------------------------------------------------------------------- invalid arguments


def test_invalid_arguments_name_the_argument():
    scenario = load_scenario("ch6/scenario1")
    with pytest.raises(ValueError, match="^n_segments"):
        build_scene(scenario, n_segments=2)
    with pytest.raises(ValueError, match="^timestep_s"):
        Bench(scenario, timestep_s=-1.0, seed=0)
    with pytest.raises(ValueError, match="^mass_scale"):
        Bench(scenario, mass_scale=0.0, seed=0)
    testbed = Bench(scenario, seed=0)
    with pytest.raises(ValueError, match="^n "):
        testbed.step(0)
    with pytest.raises(ValueError, match="^displacement_mm"):
        testbed.set_guide_displacement(25.0)
    with pytest.raises(ValueError, match="^force_N"):
        testbed.set_guide_force(float("nan"))
    with pytest.raises(ValueError, match="^guide"):
        Bench(load_scenario("ch3/sec333-tissue1"), seed=0).set_guide_force(1.0)


# ------------------------------------------------------------------ sensor chain and ultrasound

PIXEL_MM = 0.064  # ultrasound pixel, thesis Section 2.3.2


@pytest.fixture(scope="module")
def clean_insertion():
    """A full Chapter 6 insertion on clean images (no speckle), then a scan back at 15 mm/s; every
    frame with the plane's true crossing and the tip z, computed here from the vertices."""
    # the thesis's cut-path rule and bevel force: its tip crosses more than 8 mm of the image
    testbed = Bench(load_scenario("ch6/scenario1", {"sensors.ultrasound_speckle": False,
                                                    "tissue.path_rule": "tip_position", "tissue.tip_force_N": 0.29}), seed=0)
    seen = []

    def keep(frame):
        p = testbed.polyline_m() * 1e3
        crossing = (np.interp(frame.probe_z_mm, p[:, 2], p[:, 0]), np.interp(frame.probe_z_mm, p[:, 2], p[:, 1]))
        inside = p[0, 2] <= frame.probe_z_mm <= p[-1, 2]
        seen.append((frame, crossing if inside else None, p[-1, 2], testbed.data.mocap_pos[testbed.scene.probe_mocap, 2] * 1e3))

    testbed.on_frame = keep
    testbed.run()
    inserted = list(seen)
    seen.clear()
    scanned = testbed.scan_back(15.0)
    return testbed, inserted, list(seen), scanned


def test_tracker_finds_the_needle_within_two_pixels_on_clean_images(clean_insertion):
    _, inserted, scan, _ = clean_insertion
    errors = []
    for frame, crossing, _, _ in inserted + scan:
        assert crossing is not None and frame.detected_xy_mm is not None
        errors.append(np.hypot(frame.detected_xy_mm[0] - crossing[0], frame.detected_xy_mm[1] - crossing[1]))
    assert max(abs(frame.true_xy_mm[1]) for frame, *_ in inserted) > 8.0  # the needle moved across the image
    assert max(errors) < 2 * PIXEL_MM
    # one frame per 1/20 s of the run (frame 0 came at reset, before on_frame was set)
    duration_s = inserted[-1][0].time_s
    assert [f.frame for f, *_ in inserted] == list(range(1, len(inserted) + 1))
    assert [f.time_s for f, *_ in inserted] == pytest.approx(0.05 * np.arange(1, len(inserted) + 1), abs=1e-9)
    # (140 - 5) mm at 5 mm/s = 27 s; the tip trails the set-point (the stage's servo spring gives
    # under the growing tissue friction, and it halves its last gap per step) and the run ends when
    # the tip reaches 140 mm: measured 27.20 s here, 27.25 s on another CPU (the last sub-micron
    # approach differs in the last bits), so the count is derived from the run's own length
    assert 27.0 < duration_s < 27.4


def test_probe_follows_the_tip_and_scans_back_at_the_set_speed(clean_insertion):
    testbed, inserted, scan, returned = clean_insertion
    surface_mm = testbed.scene.geometry.surface_z_m * 1e3
    for frame, _, tip_z_mm, stage_mm in inserted:
        assert frame.probe_z_mm == pytest.approx(max(tip_z_mm - 1.0, surface_mm), abs=1e-6)
        assert stage_mm == pytest.approx(frame.probe_z_mm, abs=1e-6)  # the probe body is on the stage
    assert [f.frame for f, *_ in scan] == [f.frame for f in returned]
    t = np.array([f.time_s for f, *_ in scan])
    z = np.array([f.probe_z_mm for f, *_ in scan])
    moving = z > surface_mm + 1e-9
    speed = -np.diff(z[moving]) / np.diff(t[moving])
    np.testing.assert_allclose(speed, 15.0, rtol=1e-6)
    assert z[-1] == pytest.approx(surface_mm) and scan[-1][0].probe_depth_mm == pytest.approx(0.0, abs=1e-9)
    assert all(f.mode == "scan_back" for f, *_ in scan)


def test_force_torque_sensor_without_noise_reads_the_true_resultant_about_its_centre():
    scenario = load_scenario("ch3/sec333-tissue1", {"sensors.force_noise_N": 0.0, "sensors.moment_noise_Nm": 0.0})
    testbed = _settled(Bench(scenario, ultrasound=False, seed=0), 40.0)
    truth, reading = testbed.sensors, testbed.measurements
    force, moment = truth["base_force_N"][:2], truth["base_Mb_Nm"]
    c = 52.75e-3  # sensor centre to clamp tip, thesis Section 3.2.1
    assert abs(force[1]) > 0.05
    np.testing.assert_allclose(reading["base_force_N"], force, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(reading["base_moment_about_sensor_Nm"], moment + force * c, rtol=1e-5, atol=1e-9)
    assert reading["guide_force_N"] is None  # the base-clamped bench has no guide


def test_filtered_force_noise_has_the_butterworth_noise_gain():
    """Std of the filtered noise = sigma * sqrt(sum h^2), h the impulse response of the 4th-order
    30 Hz Butterworth at the 100 Hz physics rate (scipy, independent of the sensor code)."""
    from scipy import signal
    sigma = 0.05
    scenario = load_scenario("ch3/sec333-tissue1", {"sensors.force_noise_N": sigma})
    testbed = Bench(scenario, ultrasound=False, seed=0)
    testbed.reset(seed=3)
    errors = []
    for _ in range(3000):
        testbed.step()
        errors.append(testbed.measurements["base_force_N"] - testbed.sensors["base_force_N"][:2])
    impulse = signal.sosfilt(signal.butter(4, 30.0, fs=100.0, output="sos"), np.eye(1, 400)[0])
    expected = sigma * math.sqrt(np.sum(impulse**2))
    assert np.std(np.array(errors)[100:], axis=0) == pytest.approx([expected, expected], rel=0.1)


def test_same_seed_same_measurements_and_images():
    scenario = load_scenario("ch6/scenario1")

    def trace(testbed, seed):
        testbed.reset(seed=seed)
        testbed.set_guide_force(-1.0)
        testbed.set_depth_command(20.0)
        readings = []
        for _ in range(30):
            testbed.step()
            m = testbed.measurements
            readings.append(np.concatenate((m["base_force_N"], m["base_moment_about_sensor_Nm"], m["guide_force_N"])))
        return np.array(readings), testbed.ultrasound.image.copy(), testbed.ultrasound.detected_xy_mm

    first, second = Bench(scenario, seed=0), Bench(scenario, seed=0)
    a, b, c = trace(first, 7), trace(second, 7), trace(first, 8)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert a[2] == b[2]
    assert np.all(a[0] != c[0]) and np.any(a[1] != c[1])


def test_guide_force_control_on_the_measured_force():
    testbed = Bench(load_scenario("ch6/scenario1"), guide_feedback="measured", ultrasound=False, seed=0)
    testbed.reset(seed=1)
    testbed.set_guide_force(-1.5)
    forces, positions = [], []
    for _ in range(1200):
        testbed.step()
        forces.append(testbed.sensors["guide_force_N"][1])
        positions.append(testbed.sensors["guide_position_mm"][1] * 1e-3)
    forces, positions = np.array(forces[200:]), np.array(positions[200:])
    assert np.mean(forces) == pytest.approx(-1.5, abs=0.01)
    # The loop passes the sensor noise into the true force. Reference: the same velocity-form PI on
    # a scalar plant f = k_s g (k_s: the needle's stiffness at the guide in series with the contact,
    # regressed from this run), fed the previous step's reading with the sensor's white noise.
    k_s = np.polyfit(positions, forces, 1)[0]
    kp, ki, _ = testbed.guide_gains
    dt, noise = testbed.model.opt.timestep, testbed.scenario.sensors.guide_noise_N
    rng = np.random.default_rng(0)
    f, g, e_prev, reading, plant = 0.0, 0.0, 0.0, 0.0, []
    for n in rng.normal(0.0, noise, 20000):
        e = -reading
        g += kp * (e - e_prev) + ki * dt * e
        e_prev, f = e, k_s * g
        reading = f + n
        plant.append(f)
    assert 2e3 < k_s < 2e4
    assert np.std(forces) == pytest.approx(np.std(plant[1000:]), rel=0.2)


def test_filter_cut_off_must_be_below_the_physics_nyquist_frequency():
    scenario = load_scenario("ch6/scenario1", {"sensors.filter_cutoff_Hz": 60.0})
    with pytest.raises(ValueError, match=r"^sensors\.filter_cutoff_Hz .*50 Hz"):
        Bench(scenario, ultrasound=False, seed=0)
    Bench(scenario, timestep_s=0.005, ultrasound=False, seed=0)  # 100 Hz Nyquist: fine


def test_render_without_gl_raises_a_clear_error(monkeypatch):
    testbed = Bench(load_scenario("ch6/scenario1"), ultrasound=False, seed=0)
    for name in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(name, raising=False)
    with pytest.raises(RuntimeError, match="MUJOCO_GL=egl"):
        testbed.render("probe", 64, 48)
    with pytest.raises(ValueError, match="^camera"):
        testbed.render("top")


def test_render_probe_and_side_views():
    import os
    if not os.environ.get("MUJOCO_GL"):
        pytest.skip("no OpenGL backend selected (set MUJOCO_GL=egl)")
    testbed = Bench(load_scenario("ch6/scenario1"), seed=0)
    testbed.set_depth_command(30.0)
    testbed.step(100)
    try:
        images = [testbed.render(camera, 160, 120) for camera in ("side", "probe")]
    except RuntimeError as error:
        pytest.skip(f"OpenGL unavailable: {error}")
    for image in images:
        assert image.shape == (120, 160, 3) and image.dtype == np.uint8
        assert image.std() > 1.0  # not a blank frame


def test_sensor_and_probe_arguments_are_checked():
    scenario = load_scenario("ch6/scenario1")
    with pytest.raises(ValueError, match="^guide_feedback"):
        Bench(scenario, guide_feedback="noisy", ultrasound=False, seed=0)
    testbed = Bench(scenario, ultrasound=False, seed=0)
    assert testbed.ultrasound is None
    with pytest.raises(ValueError, match="^ultrasound"):
        testbed.scan_back()
    with pytest.raises(ValueError, match="^mode"):
        testbed.set_probe_mode("sideways")
    with pytest.raises(ValueError, match="^speed_mm_s"):
        testbed.set_probe_mode("scan_back", -1.0)


def test_run_scans_back_after_the_insertion_when_the_scenario_asks():
    scenario = load_scenario("ch6/scenario1", {"insertion.depth_mm": 20.0, "sensors.probe_mode": "scan_back",
                                                "sensors.probe_speed_mm_s": 10.0})
    testbed = Bench(scenario, seed=0)
    record = testbed.run().arrays()
    surface_mm = testbed.scene.geometry.surface_z_m * 1e3
    held = record["depth_mm"] >= 20.0 - 1e-6
    assert record["probe_z_mm"][-1] == pytest.approx(surface_mm)
    # the scan from 19 mm deep at 10 mm/s takes 1.9 s with the needle held at the final depth
    assert record["time_s"][-1] - record["time_s"][np.argmax(held)] == pytest.approx(1.9, abs=0.1)
    assert np.all(np.isfinite(record["tracked_y_mm"]))
