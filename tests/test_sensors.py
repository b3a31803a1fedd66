"""Tests of needlesim.sensors (thesis Sections 2.1, 2.2 and 3.2.1) against independent references.

References: scipy.signal.sosfilt / lfilter on coefficients designed here with scipy.signal.butter,
scipy.signal.sosfreqz, the closed-form magnitude of a bilinear-transformed Butterworth filter,
the lever-arm relation written out here (and as a torque vector with numpy.cross), and the
statistics of Gaussian white noise (and of its linearly filtered version).
"""

import numpy as np
import pytest
from scipy import signal

from needlesim.sensors import (
    DEFAULT_NOISE_FORCE_N,
    DEFAULT_NOISE_MOMENT_NM,
    ForceTorqueSensor,
    GuideForceSensor,
    StreamingButterworth,
)

FS_HZ, FC_HZ, ORDER = 1000.0, 30.0, 4  # Section 2.1: 4th-order Butterworth, ~30 Hz; 1 kHz loop
C_M = 52.75e-3  # Section 3.2.1: sensor centre to clamp tip, c = 52.75 mm


def reference_sos(order=ORDER, fc=FC_HZ, fs=FS_HZ):
    return signal.butter(order, fc, fs=fs, output="sos")


def bilinear_butterworth_gain(f_hz, order=ORDER, fc=FC_HZ, fs=FS_HZ):
    """|H| of the pre-warped bilinear Butterworth low-pass.

    |H(f)| = 1 / sqrt(1 + (tan(pi f / fs) / tan(pi fc / fs))^(2 N)).
    """
    ratio = np.tan(np.pi * f_hz / fs) / np.tan(np.pi * fc / fs)
    return 1.0 / np.sqrt(1.0 + ratio ** (2 * order))


# ---------------------------------------------------------------- StreamingButterworth


@pytest.mark.parametrize("channels", [1, 4])
def test_update_loop_equals_sosfilt_over_whole_signal(channels):
    rng = np.random.default_rng(1)
    x = rng.standard_normal((2000, channels)) + np.linspace(0.0, 3.0, 2000)[:, None]
    reference = signal.sosfilt(reference_sos(), x, axis=0)
    filt = StreamingButterworth(channels=channels)
    if channels == 1:
        out = np.array([filt.update(float(v)) for v in x[:, 0]])[:, None]
    else:
        out = np.array([filt.update(row) for row in x])
    np.testing.assert_allclose(out, reference, rtol=0, atol=1e-12)


@pytest.mark.parametrize("channels", [1, 3])
def test_process_random_blocks_equals_sosfilt_and_update(channels):
    rng = np.random.default_rng(2)
    x = rng.standard_normal((3000, channels))
    reference = signal.sosfilt(reference_sos(), x, axis=0)
    filt = StreamingButterworth(channels=channels)
    cuts = np.sort(rng.choice(np.arange(1, 3000), 25, replace=False))
    edges = np.concatenate(([0], cuts, [3000]))
    pieces = []
    for start, stop in zip(edges[:-1], edges[1:]):
        block = x[start:stop, 0] if channels == 1 else x[start:stop]
        if stop - start > 40:
            pieces.append(np.asarray(filt.process(block)).reshape(-1, channels))
        else:  # mix in per-sample updates: the state must carry across both paths
            for v in block:
                y = filt.update(v if channels > 1 else float(v))
                pieces.append(np.atleast_1d(y).reshape(1, channels))
    np.testing.assert_allclose(np.vstack(pieces), reference, rtol=0, atol=1e-12)


def test_magnitude_response_minus_3dB_at_cutoff_and_unit_dc_gain():
    filt = StreamingButterworth(order=4, cutoff_hz=30.0, sample_rate_hz=1000.0)
    _, h = signal.sosfreqz(filt.sos, worN=[0.0, 30.0, 300.0], fs=1000.0)
    gain_dB = 20.0 * np.log10(np.abs(h))
    assert gain_dB[0] == pytest.approx(0.0, abs=1e-9)
    assert gain_dB[1] == pytest.approx(-10.0 * np.log10(2.0), abs=1e-6)  # -3.0103 dB
    assert gain_dB[2] == pytest.approx(20.0 * np.log10(bilinear_butterworth_gain(300.0)), abs=1e-6)
    assert filt.sos.shape == (2, 6)  # 4th order: two biquads


@pytest.mark.parametrize("f_hz", [5.0, 30.0, 80.0])
def test_streamed_sinusoid_amplitude_matches_closed_form_gain(f_hz):
    filt = StreamingButterworth()
    t = np.arange(3000) / FS_HZ
    out = np.array([filt.update(v) for v in np.sin(2 * np.pi * f_hz * t)])
    steady = slice(1000, None)  # transient (~0.1 s) long gone
    phase = 2 * np.pi * f_hz * t[steady]
    basis = np.column_stack((np.sin(phase), np.cos(phase)))
    coefficients, *_ = np.linalg.lstsq(basis, out[steady], rcond=None)
    assert np.hypot(*coefficients) == pytest.approx(bilinear_butterworth_gain(f_hz), rel=1e-6)


def test_steady_state_reset_gives_no_transient_for_constant_input():
    level = np.array([2.5, -0.7, 0.03, 1e3])
    filt = StreamingButterworth(channels=4)
    filt.reset(initial_value=level)
    out = np.array([filt.update(level) for _ in range(200)])
    np.testing.assert_allclose(out, np.broadcast_to(level, out.shape), rtol=1e-12, atol=1e-12)
    block = filt.process(np.tile(level, (500, 1)))
    np.testing.assert_allclose(block, np.broadcast_to(level, block.shape), rtol=1e-12, atol=1e-12)
    filt.reset()  # from rest, the same input shows the start-up transient
    assert abs(filt.update(level)[0] - level[0]) > 0.5 * abs(level[0])
    scalar = StreamingButterworth()
    scalar.reset(initial_value=4.0)
    assert scalar.update(4.0) == pytest.approx(4.0, rel=1e-12)


def test_state_is_the_sosfilt_final_condition():
    x = np.random.default_rng(3).standard_normal((400, 2))
    filt = StreamingButterworth(channels=2)
    filt.process(x)
    _, zf = signal.sosfilt(reference_sos(), x, axis=0, zi=np.zeros((2, 2, 2)))
    np.testing.assert_allclose(filt.state, zf, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"order": 0}, "order"),
        ({"order": 2.5}, "order"),
        ({"cutoff_hz": 0.0}, "cutoff_hz"),
        ({"cutoff_hz": 500.0}, "cutoff_hz"),
        ({"cutoff_hz": float("nan")}, "cutoff_hz"),
        ({"sample_rate_hz": -1.0}, "sample_rate_hz"),
        ({"channels": 0}, "channels"),
    ],
)
def test_filter_invalid_constructor_arguments(kwargs, name):
    with pytest.raises(ValueError, match=f"^{name}"):
        StreamingButterworth(**kwargs)


def test_filter_invalid_samples_blocks_and_reset_values():
    filt = StreamingButterworth(channels=2)
    for bad in (1.0, [1.0, 2.0, 3.0], np.zeros((2, 1)), [1.0, float("inf")], ["a", "b"]):
        with pytest.raises(ValueError, match="^sample"):
            filt.update(bad)
    for bad in (np.zeros(5), np.zeros((5, 3)), np.full((4, 2), np.nan)):
        with pytest.raises(ValueError, match="^block"):
            filt.process(bad)
    with pytest.raises(ValueError, match="^initial_value"):
        filt.reset(initial_value=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="^sample"):
        StreamingButterworth().update(float("nan"))


# ---------------------------------------------------------------- ForceTorqueSensor


def test_noiseless_reading_is_the_sensor_centre_moment_after_settling():
    F_b = np.array([-0.31, 0.42])  # N
    M_b = np.array([0.012, -0.027])  # N m about the clamp
    sensor = ForceTorqueSensor(noise_force_N=0.0, noise_moment_Nm=0.0, seed=0)
    for _ in range(400):  # 0.4 s: the 30 Hz filter has settled to ~1e-9
        F, M_R = sensor.measure(F_b, M_b)
    np.testing.assert_allclose(F, F_b, rtol=0, atol=1e-9)
    np.testing.assert_allclose(M_R, M_b + F_b * C_M, rtol=0, atol=1e-9)
    F_raw, M_raw = sensor.raw
    np.testing.assert_allclose(M_raw, M_b + F_b * C_M, rtol=0, atol=1e-15)
    # the same through the block path, and the thesis's correction M_b = M_R - F c recovers M_b
    sensor.reset()
    F_blk, M_blk = sensor.measure(np.tile(F_b, (400, 1)), np.tile(M_b, (400, 1)))
    np.testing.assert_allclose(M_blk[-1] - F_blk[-1] * C_M, M_b, rtol=0, atol=1e-9)


def test_moment_axes_match_the_torque_vector_of_a_point_load():
    # Point load P = (Px, Py, 0) at z from the clamp; sensor centre at z = -c. Conventions:
    # M_y = P_y z in the y-z plane and M_x = P_x z in the x-z plane, i.e. tau = (-M_y, M_x, .).
    P, z = np.array([0.2, -0.5, 0.0]), 0.12
    sensor = ForceTorqueSensor(noise_force_N=0.0, noise_moment_Nm=0.0, filter=None)
    _, M_R = sensor.measure(P[:2], [P[0] * z, P[1] * z])
    tau = np.cross([0.0, 0.0, z + C_M], P)
    np.testing.assert_allclose(M_R, [tau[1], -tau[0]], rtol=1e-13, atol=0)
    assert sensor.filter is None
    other = ForceTorqueSensor(noise_force_N=0.0, noise_moment_Nm=0.0, filter=None, offset_mm=10.0)
    np.testing.assert_allclose(other.measure(P[:2], [0.0, 0.0])[1], P[:2] * 10e-3, rtol=1e-13)


def test_unfiltered_noise_statistics_match_configuration():
    n = 100_000
    sensor = ForceTorqueSensor(noise_force_N=0.4, noise_moment_Nm=0.01, filter=None, seed=11)
    true_F, true_M = np.array([1.0, -2.0]), np.array([0.05, 0.1])
    F, M_R = sensor.measure(np.tile(true_F, (n, 1)), np.tile(true_M, (n, 1)))
    error = np.column_stack((F - true_F, M_R - (true_M + true_F * C_M)))
    sigma = np.array([0.4, 0.4, 0.01, 0.01])
    assert np.all(np.abs(error.mean(axis=0)) < 5 * sigma / np.sqrt(n))  # mean: sigma / sqrt(n)
    np.testing.assert_allclose(error.std(axis=0), sigma, rtol=5 / np.sqrt(2 * n))  # std of std
    correlation = np.corrcoef(error.T)[np.triu_indices(4, 1)]
    assert np.all(np.abs(correlation) < 5 / np.sqrt(n))  # independent channels


def test_filtered_noise_std_matches_white_noise_through_the_filter():
    n = 100_000
    sigma = np.array([DEFAULT_NOISE_FORCE_N] * 2 + [DEFAULT_NOISE_MOMENT_NM] * 2)
    sensor = ForceTorqueSensor(seed=5)  # defaults: noise levels and the Section 2.1 filter
    F, M_R = sensor.measure(np.zeros((n, 2)), np.zeros((n, 2)))
    error = np.column_stack((F, M_R))[500:]  # skip the build-up of the noise variance from rest
    # reference: impulse response of the same design via lfilter on (b, a), not sosfilt
    b, a = signal.butter(ORDER, FC_HZ, fs=FS_HZ)
    h = signal.lfilter(b, a, np.r_[1.0, np.zeros(2999)])
    expected_std = sigma * np.sqrt(np.sum(h**2))
    rho = np.correlate(h, h, mode="full") / np.sum(h**2)  # autocorrelation of the filtered noise
    rel_tol = 5 * 0.5 * np.sqrt(2 * np.sum(rho**2) / len(error))  # 5 sigma of the sample std
    np.testing.assert_allclose(error.std(axis=0), expected_std, rtol=rel_tol)
    assert 0.2 < np.sqrt(np.sum(h**2)) < 0.3  # about a quarter of the raw noise remains
    assert np.all(np.abs(error.mean(axis=0)) < 5 * sigma / np.sqrt(len(error)))


def test_seed_determinism_reset_and_block_equivalence():
    rng = np.random.default_rng(9)
    F = rng.normal(0.0, 0.5, (300, 2))
    M = rng.normal(0.0, 0.02, (300, 2))
    a, b = ForceTorqueSensor(seed=42), ForceTorqueSensor(seed=42)
    per_sample = [a.measure(f, m) for f, m in zip(F, M)]
    F_a, M_a = (np.array(x) for x in zip(*per_sample))
    F_b, M_b = b.measure(F, M)  # one block: the same noise stream and filter
    np.testing.assert_allclose(F_a, F_b, rtol=0, atol=1e-12)
    np.testing.assert_allclose(M_a, M_b, rtol=0, atol=1e-12)
    a.reset()  # replays seed 42
    np.testing.assert_allclose(a.measure(F, M)[0], F_b, rtol=0, atol=1e-12)
    a.reset(seed=43)
    assert not np.allclose(a.measure(F, M)[0], F_b)
    unseeded = ForceTorqueSensor()
    first = unseeded.measure(F, M)[0]
    unseeded.reset()
    np.testing.assert_array_equal(unseeded.measure(F, M)[0], first)


def test_reading_is_the_filter_of_the_raw_sample_through_rest_and_load():
    """The sensor filters its true inputs and its noise apart (superposition): the readings are
    still the filter of the raw samples (true + noise), checked against sosfilt on the raw series
    for a load that is exactly zero first (the filter kept at rest, no arithmetic) and then
    applied, per sample and as blocks, for both sensors; the filter's rest state and its end."""
    sos = reference_sos()
    rng = np.random.default_rng(4)
    F, M = rng.normal(0.0, 0.5, (900, 2)), rng.normal(0.0, 0.02, (900, 2))
    F[:400], M[:400] = 0.0, 0.0  # the template's chuck until sample 400
    ft = ForceTorqueSensor(seed=8)
    guide = GuideForceSensor(noise_N=0.1, filter="thesis", seed=8)
    readings, raws, guide_readings, guide_raws = [], [], [], []
    for k in range(F.shape[0]):
        if k == 400:
            assert ft.filter.at_rest and guide.filter.at_rest  # zero loads so far
        readings.append(ft.measure_sample(*F[k].tolist(), *M[k].tolist()))
        raws.append(np.concatenate(ft.raw))
        guide_readings.append(guide.measure_sample(*F[k].tolist()))
        guide_raws.append(guide.raw)
    assert not ft.filter.at_rest
    np.testing.assert_allclose(readings, signal.sosfilt(sos, np.array(raws), axis=0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(guide_readings, signal.sosfilt(sos, np.array(guide_raws), axis=0),
                               rtol=0, atol=1e-12)
    ft.reset()
    assert ft.filter.at_rest
    block_F, block_M = ft.measure(F, M)
    raw_F, raw_M = ft.raw
    np.testing.assert_allclose(np.column_stack((block_F, block_M)),
                               signal.sosfilt(sos, np.column_stack((raw_F, raw_M)), axis=0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.column_stack((block_F, block_M)), readings, rtol=0, atol=1e-12)


def test_filter_at_rest_passes_zeros_without_leaving_rest():
    filt = StreamingButterworth(ORDER, FC_HZ, FS_HZ, channels=2)
    assert filt.at_rest
    assert filt.update([0.0, 0.0]).tolist() == [0.0, 0.0] and filt.process(np.zeros((5, 2))).tolist() == [[0.0] * 2] * 5
    assert filt.at_rest and not filt.state.any()
    assert filt.update([0.0, 1.0])[1] > 0.0 and not filt.at_rest
    filt.reset(initial_value=[0.0, 2.0])  # a steady state: not at rest
    assert not filt.at_rest
    np.testing.assert_allclose(filt.process(np.zeros((3, 2)))[:, 1], signal.sosfilt(
        reference_sos(), np.zeros(3), zi=signal.sosfilt_zi(reference_sos()) * 2.0)[0], rtol=0, atol=1e-12)
    filt.reset()
    assert filt.at_rest


def test_interleaved_samples_and_blocks_read_one_noise_stream():
    """Samples and blocks in any order (across the sensors' batched noise draws) read the same
    noise stream as one block, for both sensors and for the plain-float path."""
    rng = np.random.default_rng(3)
    F = rng.normal(0.0, 0.5, (700, 2))
    M = rng.normal(0.0, 0.02, (700, 2))
    whole_ft, whole_guide = ForceTorqueSensor(seed=5), GuideForceSensor(noise_N=0.1, seed=5)
    F_ref, M_ref = whole_ft.measure(F, M)
    G_ref = whole_guide.measure(F)
    ft, guide = ForceTorqueSensor(seed=5), GuideForceSensor(noise_N=0.1, seed=5)
    pieces_F, pieces_M, pieces_G, k = [], [], [], 0
    for size in (1, 255, 1, 3, 300, 1, 1, 138):  # crosses the draws of 256 samples
        if size == 1:
            out = ft.measure_sample(*F[k], *M[k])
            pieces_F.append([out[:2]])
            pieces_M.append([out[2:]])
            pieces_G.append([guide.measure_sample(*F[k])])
        else:
            f, m = ft.measure(F[k:k + size], M[k:k + size])
            pieces_F.append(f)
            pieces_M.append(m)
            pieces_G.append(guide.measure(F[k:k + size]))
        k += size
    assert k == len(F)
    np.testing.assert_allclose(np.concatenate(pieces_F), F_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.concatenate(pieces_M), M_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.concatenate(pieces_G), G_ref, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="finite"):
        ft.measure_sample(0.0, float("nan"), 0.0, 0.0)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"noise_force_N": -0.1}, "noise_force_N"),
        ({"noise_moment_Nm": float("nan")}, "noise_moment_Nm"),
        ({"offset_mm": -1.0}, "offset_mm"),
        ({"filter": StreamingButterworth(channels=2)}, "filter"),
        ({"filter": "butter"}, "filter"),
        ({"seed": -3}, "seed"),
        ({"seed": 1.5}, "seed"),
    ],
)
def test_force_torque_invalid_arguments(kwargs, name):
    with pytest.raises(ValueError, match=f"^{name}"):
        ForceTorqueSensor(**kwargs)


def test_force_torque_invalid_measure_arguments():
    sensor = ForceTorqueSensor(seed=0)
    with pytest.raises(ValueError, match="^force_N"):
        sensor.measure([0.1, float("nan")], [0.0, 0.0])
    with pytest.raises(ValueError, match="^force_N"):
        sensor.measure(np.zeros((5, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="^moment_Nm"):
        sensor.measure(np.zeros((5, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="^moment_Nm"):
        sensor.measure([0.0, 0.0], np.zeros((3, 2)))
    with pytest.raises(ValueError, match="^seed"):
        sensor.reset(seed=-1)


# ---------------------------------------------------------------- GuideForceSensor


def test_guide_sensor_noise_filter_and_determinism():
    n = 100_000
    sensor = GuideForceSensor(noise_N=0.2, seed=3)
    assert sensor.filter is None
    true = np.array([-2.5, 0.7])  # Chapter 5: F_l = -2.5 N pushes toward -y
    error = sensor.measure(np.tile(true, (n, 1))) - true
    assert np.all(np.abs(error.mean(axis=0)) < 5 * 0.2 / np.sqrt(n))
    np.testing.assert_allclose(error.std(axis=0), 0.2, rtol=5 / np.sqrt(2 * n))
    np.testing.assert_allclose(sensor.raw - true, error, rtol=0, atol=1e-12)

    quiet = GuideForceSensor(noise_N=0.0, filter=StreamingButterworth(channels=2))
    for _ in range(400):
        reading = quiet.measure(true)
    np.testing.assert_allclose(reading, true, rtol=0, atol=1e-9)

    a, b = GuideForceSensor(filter="thesis", seed=8), GuideForceSensor(filter="thesis", seed=8)
    per_sample = np.array([a.measure(true) for _ in range(50)])
    np.testing.assert_allclose(per_sample, b.measure(np.tile(true, (50, 1))), rtol=0, atol=1e-12)


def test_guide_sensor_invalid_arguments():
    with pytest.raises(ValueError, match="^noise_N"):
        GuideForceSensor(noise_N=-1.0)
    with pytest.raises(ValueError, match="^filter"):
        GuideForceSensor(filter=StreamingButterworth(channels=4))
    with pytest.raises(ValueError, match="^force_N"):
        GuideForceSensor().measure([1.0, 2.0, 3.0])
