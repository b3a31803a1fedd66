"""Rerun recordings (needlesim.recording), read back through Rerun's own reader (rerun.chunk.RrdReader).

References: the run's result.json (written by the runner, not by the recorder) for every logged
series and the final shape; the conventions (time = depth / speed, M_b = M_R - F_b c, image pixel
centres) written out here; a synthetic ultrasound frame with a known centre.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from rerun.chunk import RrdReader

import needlesim
from needlesim.recording import NeedleRecorder
from needlesim.runner import write_run

NS = 1e-9


def read_back(path):
    """{entity: {"static": bool, "sim_time_s": array, "depth_um": array, component: [row values]}}, the
    temporal rows sorted by time (a component missing from a row reads None)."""
    rows, static = {}, set()
    for chunk in RrdReader(path).stream():
        entity = chunk.entity_path.lstrip("/")
        rows.setdefault(entity, [])
        if chunk.is_static:
            static.add(entity)
            continue
        assert set(chunk.timeline_names) == {"sim_time", "depth_um"}, entity
        record = chunk.to_record_batch()
        times_ns = record.column("sim_time").cast("int64").to_pylist()
        depths = record.column("depth_um").to_pylist()
        components = {name: record.column(name).to_pylist() for name in record.schema.names if ":" in name}
        for i, (t, d) in enumerate(zip(times_ns, depths)):
            rows[entity].append((t * NS, d, {c: values[i] for c, values in components.items()}))
    entities = {}
    for entity, entries in rows.items():
        entries.sort(key=lambda row: row[0])
        entry = {"static": entity in static, "sim_time_s": np.array([r[0] for r in entries]),
                 "depth_um": np.array([r[1] for r in entries], dtype=int)}
        for component in {c for r in entries for c in r[2]}:
            entry[component] = [r[2].get(component) for r in entries]
        entities[entity] = entry
    return entities


def scalars(entry):
    return np.array([row[0] for row in entry["Scalars:scalars"]])


def test_base_clamped_run_records_the_clamp_and_the_estimators(tmp_path):
    from needlesim.recording import run_recorded

    scenario = needlesim.load_scenario("ch3/sec333-tissue1", {"insertion.depth_mm": 30.0})
    result = run_recorded(scenario, "model", tmp_path / "est.rrd")
    series = {k: np.asarray(v, dtype=float) for k, v in result.to_json()["series"].items()}
    entities = read_back(tmp_path / "est.rrd")
    assert "world/clamp" in entities and "world/template" not in entities
    for number in scenario.options.models:
        name = f"model{number}"
        np.testing.assert_array_equal(scalars(entities[f"plots/tip_mm/{name}"]), series[f"{name}_estimate_tip_mm"])
        np.testing.assert_allclose(scalars(entities[f"plots/tip_error_mm/{name}"]),
                                   series[f"{name}_estimate_tip_mm"] - series["tip_mm"], atol=1e-12)
    # the clamp travels with the stage (scene frame: z = 0 is its initial position): the final needle
    # runs from the clamp, at the stage's travel, to L beyond it
    last = np.array(entities["world/needle"]["LineStrips3D:strips"][-1][0])
    travel = scenario.insertion.depth_mm - scenario.insertion.pre_insertion_mm
    assert last[0, 2] == pytest.approx(travel, abs=1e-3)
    assert last[-1, 2] == pytest.approx(travel + scenario.setup.free_length_mm, abs=1e-3)
    assert len(entities["plots/base_force_N/measured"]["sim_time_s"]) == result.metrics["physics_steps"] + 1


def test_scene_rate_decimates_frames_but_not_plots(tmp_path):
    samples = 101
    time = np.arange(samples) * 0.01                          # 100 Hz of simulated time
    with NeedleRecorder(tmp_path / "rate.rrd", scene_rate_hz=20.0) as recorder:
        logged = [recorder.log_frame(t, 10 * t, [[0, 0, 0], [0, t, 10 + t]]) for t in time]
        for t in time:
            recorder.log_scalars(t, 10 * t, {"tip_mm/truth": t, "other_quantity/probe": np.nan})
    entities = read_back(tmp_path / "rate.rrd")
    # 20 Hz out of 100 Hz: every fifth sample, the last one included
    assert np.flatnonzero(logged).tolist() == list(range(0, samples, 5))
    assert len(entities["world/needle"]["sim_time_s"]) == 21
    assert len(entities["plots/tip_mm/truth"]["sim_time_s"]) == samples
    assert "plots/other_quantity/probe" not in entities          # only NaN: nothing logged


def test_frames_carry_the_model_shapes_they_are_given(tmp_path):
    """``log_frame(model_shapes_mm=...)``: each named shape at ``world/models/<name>`` (a script's
    own estimator, say); names that are no entity path are refused."""
    needle = [[0.0, 0.0, 0.0], [0.0, 1.0, 50.0]]
    with NeedleRecorder(tmp_path / "m.rrd") as recorder:
        recorder.log_frame(0.0, 0.0, needle, model_shapes_mm={"model5": [[0.0, 0.0, 0.0], [0.0, 1.2, 50.0]]}, force=True)
        with pytest.raises(ValueError, match="^model_shapes_mm names"):
            recorder.log_frame(0.1, 0.5, needle, model_shapes_mm={"bad name": needle}, force=True)
    strip = np.array(read_back(tmp_path / "m.rrd")["world/models/model5"]["LineStrips3D:strips"][0][0])
    np.testing.assert_allclose(strip, [[0.0, 0.0, 0.0], [0.0, 1.2, 50.0]], atol=1e-6)


def test_ctrl_c_mid_run_leaves_a_readable_recording(tmp_path):
    path = tmp_path / "interrupted.rrd"
    with pytest.raises(KeyboardInterrupt), NeedleRecorder(path, scene_rate_hz=20.0) as recorder:
        for k in range(1000):
            t = 0.01 * k
            recorder.log_scalars(t, t * 5.0, {"tip_mm/truth": 0.1 * k})
            recorder.log_frame(t, t * 5.0, [[0.0, 0.0, 0.0], [0.0, 0.1 * k, 36.0 + 5.0 * t]])
            if k == 42:
                raise KeyboardInterrupt
    entities = read_back(path)
    np.testing.assert_allclose(scalars(entities["plots/tip_mm/truth"]), 0.1 * np.arange(43))
    needle = entities["world/needle"]
    # frames at k = 0, 5, ..., 40 and the newest skipped one (k = 42), written on close
    assert len(needle["sim_time_s"]) == 10
    assert needle["sim_time_s"][-1] == pytest.approx(0.42)
    assert np.array(needle["LineStrips3D:strips"][-1][0])[-1, 1] == pytest.approx(4.2)


def test_ultrasound_frame_with_detected_and_true_centre(tmp_path):
    rows, cols, pixel = 64, 80, 0.064
    image = np.zeros((rows, cols))
    image[20:24, 50:54] = 1.0
    true_xy = (-0.5, 1.2)           # mm: row = x / p + (R - 1) / 2, col = y / p + (C - 1) / 2
    with NeedleRecorder(tmp_path / "us.rrd") as recorder:
        recorder.log_ultrasound(1.0, image, (-0.45, 1.25), true_xy, depth_mm=5.0, pixel_mm=pixel)
        recorder.log_ultrasound(1.1, image, None, true_xy, depth_mm=5.5, pixel_mm=pixel)
    entities = read_back(tmp_path / "us.rrd")
    assert len(entities["ultrasound/image"]["sim_time_s"]) == 2
    image_format = entities["ultrasound/image"]["Image:format"][0][0]
    assert (image_format["width"], image_format["height"]) == (cols, rows)
    blob = np.frombuffer(bytes(entities["ultrasound/image"]["Image:buffer"][0][0]), dtype=np.uint8).reshape(rows, cols)
    np.testing.assert_array_equal(blob, (image * 255).astype(np.uint8))
    true_point = entities["ultrasound/true"]["Points2D:positions"][0][0]
    assert true_point == pytest.approx([1.2 / pixel + (cols - 1) / 2, -0.5 / pixel + (rows - 1) / 2], abs=1e-3)
    detected = entities["ultrasound/detected"]["Points2D:positions"]
    assert detected[0][0] == pytest.approx([1.25 / pixel + (cols - 1) / 2, -0.45 / pixel + (rows - 1) / 2], abs=1e-3)
    assert detected[1] == []                                    # not found in the second frame
    assert scalars(entities["plots/tip_mm/ultrasound"]).tolist() == [1.25]


def test_invalid_arguments_name_the_argument(tmp_path):
    with pytest.raises(ValueError, match="^scene_rate_hz"):
        NeedleRecorder(tmp_path / "a.rrd", scene_rate_hz=0.0)
    with NeedleRecorder(tmp_path / "b.rrd") as recorder:
        with pytest.raises(ValueError, match="^needle_mm"):
            recorder.log_frame(0.0, 0.0, [1.0, 2.0, 3.0])
        with pytest.raises(ValueError, match="^values"):
            recorder.log_scalars(0.0, 0.0, {"tip_mm": 1.0})
        with pytest.raises(ValueError, match="^values"):
            recorder.log_series([0.0, 1.0], [0.0, 1.0], {"tip_mm/truth": [1.0]})
        with pytest.raises(ValueError, match="^depth_mm"):
            recorder.log_series([0.0, 1.0], [0.0], {})
        with pytest.raises(ValueError, match="^image"):
            recorder.log_ultrasound(0.0, np.zeros((2, 2, 2)), None, None, depth_mm=0.0)
        with pytest.raises(ValueError, match="^tissue_z_mm"):
            recorder.log_scene(tissue_z_mm=(36.0, 10.0))


def needlesim_cmd(*args, cwd):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    return subprocess.run([sys.executable, "-m", "needlesim", *args], capture_output=True, text=True,
                          check=False, cwd=cwd, env=env, timeout=120)


def test_cli_record_then_view_without_a_display(tmp_path):
    ran = needlesim_cmd("run", "ch6/control1", "--engine", "model", "--set", "insertion.depth_mm=30", "--out", "res",
                        "--record", "rec/run.rrd", cwd=tmp_path)
    assert ran.returncode == 0, ran.stderr
    saved = json.loads((tmp_path / "res" / "result.json").read_text())
    entities = read_back(tmp_path / "rec" / "run.rrd")
    # the reset state and every time step of the model bench
    assert len(entities["plots/tip_mm/truth"]["sim_time_s"]) == saved["metrics"]["physics_steps"] + 1
    np.testing.assert_allclose(scalars(entities["plots/tip_mm/ultrasound"])[-1], saved["series"]["ultrasound_tip_mm"][-1])
    viewed = needlesim_cmd("view", "rec/run.rrd", cwd=tmp_path)
    assert viewed.returncode == 2
    lines = viewed.stderr.strip().splitlines()
    assert len(lines) == 1 and "no display" in lines[0] and "rerun rec/run.rrd" in lines[0]
    missing = needlesim_cmd("view", "nothing.rrd", cwd=tmp_path)
    assert missing.returncode == 2 and missing.stderr.startswith("needlesim: error: FILE")
    damaged = bytearray((tmp_path / "rec" / "run.rrd").read_bytes())   # a damaged middle, footer intact
    middle = len(damaged) // 3
    damaged[middle:middle + 2000] = bytes(b ^ 0x5A for b in damaged[middle:middle + 2000])
    (tmp_path / "damaged.rrd").write_bytes(bytes(damaged))
    refused = needlesim_cmd("view", "damaged.rrd", cwd=tmp_path)
    assert refused.returncode == 2 and len(refused.stderr.strip().splitlines()) == 1
    assert refused.stderr.startswith("needlesim: error: FILE: damaged.rrd is not a readable Rerun recording")
    sweep = needlesim_cmd("run", "ch6/sensitivity", "--record", "x.rrd", cwd=tmp_path)
    assert sweep.returncode == 2 and "--record" in sweep.stderr


# ---------------------------------------------------------------------- a bench as it runs (either engine)


class KeepingRecorder(NeedleRecorder):
    """Keeps the testbed it is attached to, and puts a frame collector on its on_frame hook before
    attaching (the recorder must chain it, not replace it)."""

    def attach(self, testbed):
        self.testbed, self.frames = testbed, []
        testbed.on_frame = self.frames.append
        super().attach(testbed)


@pytest.fixture(scope="module", params=["model", "sim"])
def sim_insertion(request, tmp_path_factory):
    """Table 6.1 scenario 1, shortened to 30 mm, recorded as it runs on each engine's bench (the
    testbed at 20 segments)."""
    from needlesim.recording import record_result_series

    engine = request.param
    folder = tmp_path_factory.mktemp(engine)
    scenario = needlesim.load_scenario("ch6/scenario1", {"insertion.depth_mm": 30.0})
    options = {"n_segments": 20} if engine == "sim" else None
    with KeepingRecorder(folder / "run.rrd") as recorder:
        result = needlesim.run(scenario, engine=engine, bench_options=options, recorder=recorder)
        plots = record_result_series(recorder, result)
    written = write_run(result, folder / "out", scenario.published)
    return scenario, json.loads((written / "result.json").read_text()), recorder, plots, \
        read_back(folder / "run.rrd"), folder / "run.rrd"


def plot_origins(path):
    reader = RrdReader(path)
    (blueprint,) = reader.blueprints()
    origins = set()
    for chunk in reader.stream(store=blueprint):
        record = chunk.to_record_batch()
        if "ViewBlueprint:space_origin" in record.schema.names:
            origins.update("/" + v[0].lstrip("/") for v in record.column("ViewBlueprint:space_origin").to_pylist() if v)
    return origins


def test_recording_carries_a_blueprint_with_the_3d_image_and_plot_views(sim_insertion):
    assert {"/world", "/ultrasound", "/plots/tip_mm", "/plots/tip_error_mm", "/plots/lateral_force_N",
            "/plots/base_force_N", "/plots/bevel_sign"} <= plot_origins(sim_insertion[-1])


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="counts native threads through /proc")
def test_recorders_one_after_another_release_their_streams_and_each_file_has_its_blueprint(tmp_path):
    """rerun-sdk keeps a closed RecordingStream (two native threads and its data) and every in-memory
    blueprint stream alive: an env with render_mode="rerun" grew by 2.2 MB and 4 threads an episode.
    Twelve recorders in a row leave at most the streams of one, and every file keeps its blueprint.
    Only Rerun's own threads are counted (its stream and batcher threads, by name), so pools that
    other tests of the same worker start or end meanwhile do not enter; a closed stream's thread
    lingers a few milliseconds, so the count is the least of ten readings, and one may linger
    (a leak of even one thread a recorder adds nine)."""
    import time

    def rerun_threads():
        def name(task):
            try:
                with open(f"/proc/self/task/{task}/comm") as comm:
                    return comm.read().strip()
            except OSError:  # the thread ended between the listing and the read
                return ""

        readings = []
        for _ in range(10):
            names = [name(task) for task in os.listdir("/proc/self/task")]
            readings.append(sum(n.startswith(("RecordingStream", "ChunkBatcher")) for n in names))
            time.sleep(0.01)
        return min(readings)

    paths = [tmp_path / f"episode-{i}.rrd" for i in range(12)]
    counts = []
    for path in paths:
        with NeedleRecorder(path, three_d=path.stem.endswith("1")) as recorder:
            recorder.log_scalars(0.0, 0.0, {"tip_mm/true": 0.1})
        counts.append(rerun_threads())
    assert counts[2] > 0, counts  # the names are Rerun's: a renamed thread would make this test vacuous
    assert counts[-1] - counts[2] <= 1, counts
    for path in paths:
        origins = plot_origins(path)
        assert {"/world", "/ultrasound", "/plots/tip_mm"} <= origins, path.name
        assert ("/plots/tip_x_mm" in origins) == path.stem.endswith("1"), path.name


def test_recorders_in_two_threads_at_once_each_write_their_own_blueprint(tmp_path):
    """The process's one blueprint stream is taken in turns: a planar and a 3D recorder opened in
    two threads at the same time each get their own layout."""
    import threading

    def record(stem, three_d):
        for i in range(4):
            with NeedleRecorder(tmp_path / f"{stem}-{i}.rrd", three_d=three_d) as recorder:
                recorder.log_scalars(0.0, 0.0, {"tip_mm/true": 0.1})

    threads = [threading.Thread(target=record, args=(stem, three_d)) for stem, three_d in (("planar", False), ("3d", True))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    for path in sorted(tmp_path.glob("*.rrd")):
        assert ("/plots/tip_x_mm" in plot_origins(path)) == path.stem.startswith("3d"), path.name
    assert len(list(tmp_path.glob("*.rrd"))) == 8


def test_planar_recording_has_no_3d_plot_view(sim_insertion):
    assert "/plots/tip_x_mm" not in plot_origins(sim_insertion[-1])
    assert not any(e.startswith(("world/obstacles", "world/target", "plots/tip_x_mm")) for e in sim_insertion[4])


def test_sim_run_entity_paths(sim_insertion):
    _, _, _, plots, entities, _ = sim_insertion
    assert plots == {"model_tip_mm": "tip_mm/model", "model_identified_tip_mm": "tip_mm/model_identified"}
    for path in ("world/needle", "world/tip_path", "world/tissue/layer_0", "world/template", "world/guide",
                 "world/probe", "world/bevel", "world/lateral_force", "ultrasound/image", "ultrasound/detected",
                 "ultrasound/true", "plots/tip_mm/truth", "plots/tip_mm/ultrasound", "plots/tip_mm/model",
                 "plots/tip_error_mm/model", "plots/base_force_N/measured", "plots/sensor_moment_Nm/measured",
                 "plots/lateral_force_N/measured", "plots/lateral_force_N/setpoint", "plots/rotation_deg/stage",
                 "plots/bevel_sign/truth"):
        assert path in entities, path
    assert entities["world/template"]["static"] and entities["world/tissue/layer_0"]["static"]
    assert "world/clamp" not in entities


def test_sim_run_truth_per_step_matches_result_json(sim_insertion):
    _, saved, recorder, _, entities, _ = sim_insertion
    series = {k: np.array(v) for k, v in saved["series"].items()}
    truth = entities["plots/tip_mm/truth"]
    # the state at attach (after reset) and one row per physics step
    assert len(truth["sim_time_s"]) == saved["metrics"]["physics_steps"] + 1
    np.testing.assert_allclose(np.diff(truth["sim_time_s"]), recorder.testbed.timestep_s, rtol=1e-6)
    # the runner samples the truth by linear interpolation between the physics steps around each depth;
    # the depth timeline holds whole micrometres, so each end of a step may be off by 0.5 um in depth
    # (each sample's tolerance: that step's slope times 1 um)
    depth, tip = truth["depth_um"] / 1000.0, scalars(truth)
    step = np.clip(np.searchsorted(depth, series["depth_mm"]), 1, depth.size - 1)
    slope = np.abs((tip[step] - tip[step - 1]) / np.maximum(depth[step] - depth[step - 1], 1e-3))
    error = np.abs(np.interp(series["depth_mm"], depth, tip) - series["tip_mm"])
    # (the last sample sits where the stage stops: the depth holds for several steps while the tip
    # settles, so a depth lookup there is ambiguous by the settling, about 1 um here)
    assert np.all(error[:-1] <= 1e-3 * slope[:-1] + 1e-9), (error, 1e-3 * slope)
    assert np.max(error[:-1]) < 1e-4 and error[-1] < 5e-3
    model = entities["plots/tip_mm/model"]
    np.testing.assert_array_equal(scalars(model), series["model_tip_mm"])
    np.testing.assert_allclose(model["sim_time_s"], series["time_s"], atol=1e-9)
    np.testing.assert_array_equal(model["depth_um"], np.round(series["depth_mm"] * 1000).astype(int))
    np.testing.assert_allclose(scalars(entities["plots/tip_error_mm/model"]), series["model_tip_mm"] - series["tip_mm"],
                               atol=1e-12)
    # before any rotation the bevel pushes along +y (conventions): on the testbed normal to the tip, the
    # final arrow (10 mm) normal to the last segment of result.json's final shape; on the model bench
    # along the base angle's +y (the small-deflection model's lateral load)
    bevel_y = scalars(entities["plots/bevel_sign/truth"])  # cos of the tip's slope (a few degrees)
    assert np.all((bevel_y > 0.99) & (bevel_y <= 1.0 + 1e-12))
    arrow = np.array(entities["world/bevel"]["Arrows3D:vectors"][-1][0])
    if recorder.testbed.engine == "model":
        assert arrow == pytest.approx([0.0, 10.0, 0.0], abs=1e-5)
        return
    z, u = (np.array(saved["final_shape"][key][-2:]) for key in ("z_mm", "u_mm"))
    tangent = np.array([0.0, u[1] - u[0], z[1] - z[0]]) / np.hypot(u[1] - u[0], z[1] - z[0])
    assert np.linalg.norm(arrow) == pytest.approx(10.0, rel=1e-5)
    assert arrow[0] == pytest.approx(0.0, abs=1e-4) and arrow[1] > 9.9
    assert arrow @ tangent == pytest.approx(0.0, abs=1e-3)


def test_sim_run_final_needle_and_guide(sim_insertion):
    scenario, saved, recorder, _, entities, _ = sim_insertion
    last = np.array(entities["world/needle"]["LineStrips3D:strips"][-1][0])
    inside = last[:, 2] >= 0.0                  # template bench: world z = 0 is the template face (scene)
    np.testing.assert_allclose(last[inside, 2], saved["final_shape"]["z_mm"], atol=1e-4)
    np.testing.assert_allclose(last[inside, 1], saved["final_shape"]["u_mm"], atol=1e-4)
    assert entities["world/needle"]["sim_time_s"][-1] == pytest.approx(saved["series"]["time_s"][-1])
    guide = np.array(entities["world/guide"]["Boxes3D:centers"][-1][0])
    assert guide[2] == pytest.approx(scenario.setup.template_to_tissue_mm - scenario.setup.guide_to_tissue_mm)
    probe = np.array(entities["world/probe"]["Boxes3D:centers"][-1][0])
    assert probe[2] == pytest.approx(recorder.testbed.ultrasound.probe_z_mm, abs=1e-4)


def test_sim_run_records_every_ultrasound_frame(sim_insertion):
    _, _, recorder, _, entities, _ = sim_insertion
    testbed, frames = recorder.testbed, recorder.frames
    count = testbed.ultrasound.frame + 1                      # frames 0..k since the reset
    image = entities["ultrasound/image"]
    assert len(image["sim_time_s"]) == count == len(frames) + 1  # frame 0 came before the hooks
    np.testing.assert_allclose(image["sim_time_s"][1:], [f.time_s for f in frames], atol=1e-9)
    geometry = testbed.ultrasound_geometry
    rows, cols = geometry.shape_px
    p = geometry.pixel_mm
    true_points = entities["ultrasound/true"]["Points2D:positions"][1:]
    detected_points = entities["ultrasound/detected"]["Points2D:positions"][1:]
    for frame, true_point, detected_point in zip(frames, true_points, detected_points):
        for xy, point in ((frame.true_xy_mm, true_point), (frame.detected_xy_mm, detected_point)):
            if xy is None:
                assert point == []
            else:       # row = x / p + (R - 1) / 2, col = y / p + (C - 1) / 2 (image centred on the axis)
                assert point[0] == pytest.approx([xy[1] / p + (cols - 1) / 2, xy[0] / p + (rows - 1) / 2], abs=1e-3)
    blob = np.frombuffer(bytes(image["Image:buffer"][-1][0]), dtype=np.uint8).reshape(rows, cols)
    assert np.abs(blob.astype(int) - np.round(frames[-1].image * 255.0)).max() <= 1


def test_ctrl_c_mid_sim_run_leaves_a_readable_recording(tmp_path):
    from needlesim.testbed import Testbed

    testbed = Testbed(needlesim.load_scenario("ch6/scenario3"), n_segments=20, seed=0)

    def interrupt(bench):
        if bench.data.time >= 0.6 - 1e-9:
            raise KeyboardInterrupt

    testbed.on_step = interrupt                   # an existing hook: the recorder chains it
    path = tmp_path / "interrupted.rrd"
    with pytest.raises(KeyboardInterrupt), NeedleRecorder(path) as recorder:
        recorder.attach(testbed)
        testbed.run()
    entities = read_back(path)
    truth = entities["plots/tip_mm/truth"]
    assert len(truth["sim_time_s"]) == 61                     # the reset state and 60 steps of 10 ms
    assert scalars(truth)[-1] == pytest.approx(testbed.tip_mm)
    needle = entities["world/needle"]
    # 20 Hz frames at 0, 0.05, ..., 0.55 s and the newest state (0.6 s), drawn on close
    assert len(needle["sim_time_s"]) == 13 and needle["sim_time_s"][-1] == pytest.approx(0.6)
    np.testing.assert_allclose(np.array(needle["LineStrips3D:strips"][-1][0]), testbed.polyline_m() * 1e3, atol=1e-4)
    assert len(entities["ultrasound/image"]["sim_time_s"]) == testbed.ultrasound.frame + 1


def test_attach_rejects_a_non_testbed(tmp_path):
    from types import SimpleNamespace

    with NeedleRecorder(tmp_path / "x.rrd") as recorder, pytest.raises(ValueError, match="^testbed"):
        recorder.attach(object())
    from needlesim.recording import record_result_series

    with NeedleRecorder(tmp_path / "y.rrd") as recorder, pytest.raises(ValueError, match="^result"):
        record_result_series(recorder, SimpleNamespace(series={"depth_mm": [1.0], "tip_mm": [0.0]}))  # no time_s


def test_cli_sim_record_and_ctrl_c(tmp_path):
    import signal
    import time

    ran = needlesim_cmd("run", "ch6/scenario1", "--engine", "sim", "--set", "insertion.depth_mm=20",
                        "--out", "res", "--record", "sim.rrd", cwd=tmp_path)
    assert ran.returncode == 0, ran.stderr
    saved = json.loads((tmp_path / "res" / "result.json").read_text())
    entities = read_back(tmp_path / "sim.rrd")
    assert len(entities["plots/tip_mm/truth"]["sim_time_s"]) == saved["metrics"]["physics_steps"] + 1
    np.testing.assert_array_equal(scalars(entities["plots/tip_mm/model"]), saved["series"]["model_tip_mm"])
    # Ctrl-C (SIGINT) in the middle of a 140 mm run: exit 130, no result, a readable partial recording
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    process = subprocess.Popen([sys.executable, "-m", "needlesim", "run", "ch6/scenario3", "--engine", "sim",
                                "--out", "cut", "--record", "cut.rrd"], cwd=tmp_path, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    def written_mb():
        return (tmp_path / "cut.rrd").stat().st_size / 1e6 if (tmp_path / "cut.rrd").exists() else 0.0

    deadline = time.monotonic() + 60    # the first 64 ultrasound frames (4 MB) mean the run is under way
    while written_mb() < 1.0 and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.02)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    assert not (tmp_path / "cut").exists()
    truth = read_back(tmp_path / "cut.rrd")["plots/tip_mm/truth"]
    assert 0 < len(truth["sim_time_s"]) < 2719


def test_result_series_keeps_the_per_frame_ultrasound_plot(tmp_path):
    from types import SimpleNamespace

    from needlesim.recording import record_result_series

    result = SimpleNamespace(series={"depth_mm": [1.0, 2.0], "time_s": [0.2, 0.4], "tip_mm": [0.1, 0.3],
                                     "ultrasound_tip_mm": [0.15, 0.2], "model5_estimate_tip_mm": [0.0, 0.5]})
    with NeedleRecorder(tmp_path / "s.rrd") as recorder:
        recorder.log_ultrasound(0.1, np.zeros((8, 8)), (0.0, 0.05), None, depth_mm=0.5)
        assert record_result_series(recorder, result) == {"model5_estimate_tip_mm": "tip_mm/model5"}
    entities = read_back(tmp_path / "s.rrd")
    assert scalars(entities["plots/tip_mm/ultrasound"]).tolist() == [0.05]          # the frame's, only
    np.testing.assert_allclose(scalars(entities["plots/tip_error_mm/ultrasound"]), [0.05, -0.1], atol=1e-12)
    np.testing.assert_allclose(scalars(entities["plots/tip_error_mm/model5"]), [-0.1, 0.2], atol=1e-12)
    np.testing.assert_allclose(entities["plots/tip_mm/model5"]["sim_time_s"], [0.2, 0.4])


# ---------------------------------------------------------------------- 3D runs: target, obstacles, both axes


def static_components(path, entity):
    """{component: its instances in the first row} of ``entity``'s static data."""
    found = {}
    for chunk in RrdReader(path).stream():
        if chunk.is_static and chunk.entity_path.lstrip("/") == entity:
            record = chunk.to_record_batch()
            found.update({name: record.column(name).to_pylist()[0] for name in record.schema.names if ":" in name})
    return found


def rotate(quaternion_xyzw, vector):
    x, y, z, w = quaternion_xyzw
    q = np.array([x, y, z])
    v = np.asarray(vector, dtype=float)
    return v + 2.0 * np.cross(q, np.cross(q, v) + w * v)


def check_target_and_obstacles(path, scenario):
    """world/target and world/obstacles/<name> against the scenario and the MuJoCo scene's geoms."""
    import mujoco

    from needlesim.conventions import MM
    from needlesim.scene import build_scene

    c = scenario.setup.template_to_tissue_mm
    target = static_components(path, "world/target")
    assert target["Points3D:positions"][0] == pytest.approx(
        [scenario.target.x_mm, scenario.target.y_mm, c + scenario.target.depth_mm], abs=1e-5)
    model = build_scene(scenario, n_segments=20).model
    for obstacle in scenario.obstacles:
        recorded = static_components(path, f"world/obstacles/{obstacle.name}")
        geom = model.geom(f"obstacle_{obstacle.name}")
        assert recorded["Cylinders3D:centers"][0] == pytest.approx(geom.pos / MM, abs=1e-4)
        assert recorded["Cylinders3D:radii"][0] == pytest.approx(geom.size[0] / MM, abs=1e-4)
        assert recorded["Cylinders3D:lengths"][0] == pytest.approx(2 * geom.size[1] / MM, abs=1e-4)
        axis = np.zeros(9)
        mujoco.mju_quat2Mat(axis, geom.quat)
        np.testing.assert_allclose(np.abs(rotate(recorded["Cylinders3D:quaternions"][0], [0, 0, 1])),
                                   np.abs(axis.reshape(3, 3)[:, 2]), atol=1e-6)
        assert recorded["Cylinders3D:labels"] == [obstacle.name]


def test_box_obstacle_matches_the_scene_geom(tmp_path):
    from needlesim.conventions import MM
    from needlesim.scene import build_scene

    scenario = needlesim.load_scenario("beyond/pubic-arch", {"insertion.depth_mm": 40.0, "target.depth_mm": 40.0})
    box = type(scenario.obstacles[0])(name="box_1", kind="box", center_mm=(-4.0, 2.0, 20.0),
                                      half_size_mm=(1.0, 2.0, 3.0))
    with NeedleRecorder(tmp_path / "box.rrd") as recorder:
        recorder.log_obstacles([box], surface_z_mm=scenario.setup.template_to_tissue_mm)
    recorded = static_components(tmp_path / "box.rrd", "world/obstacles/box_1")
    import dataclasses

    geom = build_scene(dataclasses.replace(scenario, obstacles=(box,)), n_segments=20).model.geom("obstacle_box_1")
    assert recorded["Boxes3D:centers"][0] == pytest.approx(geom.pos / MM, abs=1e-4)
    assert recorded["Boxes3D:half_sizes"][0] == pytest.approx(geom.size / MM, abs=1e-4)


@pytest.mark.parametrize("engine", ["model", "sim"])
def test_3d_run_records_target_obstacles_and_both_axes(tmp_path, engine):
    from needlesim.recording import record_result_series

    scenario = needlesim.load_scenario("beyond/pubic-arch", {"insertion.depth_mm": 40.0, "target.depth_mm": 40.0})
    with KeepingRecorder(tmp_path / "sim3d.rrd", three_d=True) as recorder:
        result = needlesim.run(scenario, engine=engine, bench_options={"n_segments": 20} if engine == "sim" else None,
                               recorder=recorder)
        record_result_series(recorder, result)
    path = tmp_path / "sim3d.rrd"
    entities = read_back(path)
    check_target_and_obstacles(path, scenario)
    testbed = recorder.testbed
    truth_x = entities["plots/tip_x_mm/truth"]
    assert scalars(truth_x)[-1] == pytest.approx(testbed.tip_x_mm, abs=1e-9)
    assert scalars(entities["plots/tip_mm/truth"])[-1] == pytest.approx(testbed.tip_mm, abs=1e-9)
    tip = np.array(entities["world/tip_path"]["LineStrips3D:strips"][-1][0])[-1]
    assert tip == pytest.approx(testbed.polyline_m()[-1] * 1000.0, abs=1e-3)
    assert abs(tip[0]) > 0.1 and abs(tip[1]) > 0.1
    # the ultrasound points are at (column, row) of the detected and true centres' (y, x)
    from needlesim.ultrasound import ImageGeometry

    frame = recorder.frames[-1]
    geometry = testbed.ultrasound_geometry
    row, col = ImageGeometry(frame.image.shape, geometry.pixel_mm, geometry.centre_mm).pixel_of(*frame.true_xy_mm)
    assert entities["ultrasound/true"]["Points2D:positions"][-1][0] == pytest.approx([col, row], abs=1e-3)
    if frame.detected_xy_mm is not None:
        assert scalars(entities["plots/tip_x_mm/ultrasound"])[-1] == pytest.approx(frame.detected_xy_mm[0])
    assert static_components(path, "ultrasound/axes")["Arrows2D:labels"] == ["y (mm)", "x (mm)"]
    assert "/plots/tip_x_mm" in plot_origins(path)


@pytest.mark.parametrize("engine", ["model", "sim"])
def test_cli_records_a_3d_scenario_on_both_engines(tmp_path, engine):
    ran = needlesim_cmd("run", "beyond/pubic-arch", "--engine", engine, "--set", "insertion.depth_mm=40",
                        "--set", "target.depth_mm=40", "--set", "sim.n_segments=20", "--out", "res",
                        "--record", "out.rrd", cwd=tmp_path)
    assert ran.returncode == 0, ran.stderr
    entities = read_back(tmp_path / "out.rrd")
    saved = json.loads((tmp_path / "res" / "result.json").read_text())
    for path in ("world/target", "world/obstacles/pubic_arch", "world/tip_path", "plots/tip_x_mm/truth"):
        assert path in entities, path
    tip = np.array(entities["world/tip_path"]["LineStrips3D:strips"][-1][0])[-1]
    assert tip[:2] == pytest.approx([saved["series"]["tip_x_mm"][-1], saved["series"]["tip_mm"][-1]], abs=0.05)
    assert "/plots/tip_x_mm" in plot_origins(tmp_path / "out.rrd")


def test_a_row_at_a_nan_time_is_refused_and_the_valid_rows_are_kept(tmp_path):
    """Rerun refuses a batch of columns holding a NaN time, valid rows included: such a row is
    refused when it is logged, naming the method."""
    from needlesim.recording import NeedleRecorder

    path = tmp_path / "nan.rrd"
    with NeedleRecorder(path) as recorder:
        recorder.log_scalars(0.0, 0.0, {"tip_mm/truth": 1.0})
        for method, call in (("log_scalars", lambda: recorder.log_scalars(float("nan"), 0.1, {"tip_mm/truth": 2.0})),
                             ("log_frame", lambda: recorder.log_frame(0.1, float("inf"), np.zeros((2, 3)))),
                             ("log_ultrasound", lambda: recorder.log_ultrasound(float("nan"), np.zeros((4, 4)), None,
                                                                                None, depth_mm=1.0))):
            with pytest.raises(ValueError, match=f"{method}: time_s and depth_mm must be finite numbers"):
                call()
        recorder.log_scalars(0.01, 0.05, {"tip_mm/truth": 3.0})
    assert scalars(read_back(path)["plots/tip_mm/truth"]).tolist() == [1.0, 3.0]
