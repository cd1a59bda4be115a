"""The EMG chain: band-pass corners, rectified-sine RMS, the 200 ms window, synthetic EMG and
its MVC normalisation, cycle summaries and measured EMG from CSV."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from exolift.experiments.biomechanics.emg import (
    DEFAULT_PROCESSING,
    EMG_RATE_HZ,
    EmgProcessing,
    EmgSummary,
    bandpass,
    bandpass_sos,
    moving_rms,
    mvc_from_recording,
    normalise,
    process,
    process_emg_csv,
    read_emg_csv,
    simulated_mvc,
    summarise,
    synthesize_emg,
)

RATE = EMG_RATE_HZ


def _db(ratio: float) -> float:
    return 20.0 * math.log10(ratio)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def _double_filter_gain(processing: EmgProcessing = DEFAULT_PROCESSING) -> float:
    """RMS kept when the synthetic carrier (spectrum |H|^4) is band-passed again (|H|^8)."""
    _, h = signal.sosfreqz(bandpass_sos(processing=processing), worN=1 << 16, fs=processing.rate_hz)
    p = np.abs(h) ** 4
    return float(np.sqrt(np.sum(p * p) / np.sum(p)))


def _constant(a: float) -> np.ndarray:
    """A constant activation as two samples (pass 1/duration_s as their rate)."""
    return np.full(2, a)


# ---------------------------------------------------------------------------------------------
# The processing chain against closed forms


def test_rectified_sine_envelope_is_amplitude_over_sqrt2() -> None:
    # Rectification leaves the RMS unchanged, so the envelope of A sin(2 pi 100 t) is A/sqrt(2);
    # 100 Hz is the band's geometric centre (sqrt(20*450) = 95 Hz), where the gain is 0 dB.
    amp = 0.7
    t = np.arange(round(2.0 * RATE)) / RATE
    env = process(amp * np.sin(2 * np.pi * 100.0 * t))
    middle = env[len(t) // 4 : 3 * len(t) // 4]
    np.testing.assert_allclose(middle, amp / math.sqrt(2.0), rtol=0.01)
    assert env.shape == t.shape


def test_bandpass_corners_and_stop_bands() -> None:
    # The Butterworth design is -3.01 dB at its corners (one pass); bandpass() runs it forwards
    # and backwards (sosfiltfilt), squaring the amplitude response: -6.02 dB at 20 and 450 Hz.
    sos = bandpass_sos()
    freqs = np.array([5.0, 20.0, 100.0, 450.0, 900.0])
    _, h = signal.sosfreqz(sos, worN=freqs, fs=RATE)
    design_db = 20.0 * np.log10(np.abs(h))
    assert design_db[[1, 3]] == pytest.approx([-3.01, -3.01], abs=0.5)

    t = np.arange(round(4.0 * RATE)) / RATE
    middle = slice(len(t) // 4, 3 * len(t) // 4)  # away from the filter's end transients
    measured_db = []
    for f in freqs:
        x = np.sin(2 * np.pi * f * t)
        measured_db.append(_db(_rms(bandpass(x)[middle]) / _rms(x[middle])))
    measured_db = np.array(measured_db)
    assert measured_db[[1, 3]] == pytest.approx([-6.02, -6.02], abs=0.5)
    assert abs(measured_db[2]) < 0.1
    assert measured_db[0] < -40.0 and measured_db[4] < -40.0
    np.testing.assert_allclose(measured_db[1:4], 2.0 * design_db[1:4], atol=0.05)


@pytest.mark.parametrize(("rate_hz", "window_s"), [(RATE, 0.2), (1000.0, 0.05)])
def test_moving_rms_step_ramps_over_the_window(rate_hz: float, window_s: float) -> None:
    processing = EmgProcessing(rate_hz=rate_hz, rms_window_s=window_s)
    w = round(window_s * rate_hz)
    assert processing.window_samples == w
    amp, start, n = 2.5, 2 * w, 6 * w
    x = np.zeros(n)
    x[start : start + 2 * w] = amp
    ms = moving_rms(x, processing=processing) ** 2 / amp**2
    rising = ms[: start + w + 5]
    last_zero = int(np.nonzero(rising < 1e-12)[0].max())
    first_full = int(np.nonzero(rising > 1.0 - 1e-12)[0].min())
    assert first_full - last_zero == w  # the ramp spans exactly the window
    # linear in mean square, and centred: half way at the burst's first sample
    np.testing.assert_allclose(ms[last_zero : first_full + 1], np.arange(w + 1) / w, atol=1e-12)
    assert ms[start] == pytest.approx(0.5, abs=1e-12)


# ---------------------------------------------------------------------------------------------
# Synthetic EMG


@pytest.mark.parametrize("a", [0.2, 0.5, 1.0])
def test_constant_activation_gives_envelope_of_that_level(a: float) -> None:
    duration = 4.0
    raw = synthesize_emg(_constant(a), 1.0 / duration, rng=np.random.default_rng(11))
    assert raw.shape == (round(duration * RATE) + 1,)
    # unit-RMS carrier plus an independent floor (their sample correlation ~ 1/sqrt(2 B T) = 2 %)
    assert _rms(raw) == pytest.approx(math.hypot(a, 0.01), rel=5e-3)
    clean = synthesize_emg(_constant(a), 1.0 / duration, rng=11, noise_floor=0.0)
    assert _rms(clean) == pytest.approx(a, rel=1e-12)
    mean = float(process(raw).mean())
    assert mean == pytest.approx(a, rel=0.05)
    # closed form of the bias: the second band-pass keeps sqrt(sum|H|^8/sum|H|^4) of the RMS
    assert mean == pytest.approx(a * _double_filter_gain(), rel=0.01)


def test_normalised_by_simulated_mvc_is_proportional_and_below_one() -> None:
    # The MVC is the peak of a 200 ms RMS of Gaussian EMG at activation 1: it exceeds the mean
    # envelope by a few s.d. of ~1/(2 sqrt(B T)) = 5 % (B ~ 430 Hz, T = 0.2 s), so a constant
    # activation a normalises to a fixed fraction (~0.88) of a, the same for every a.
    duration = 4.0
    for mvc_seed in (1, 2, 3):
        mvc = simulated_mvc(rng=np.random.default_rng(mvc_seed))
        fractions = []
        for k, a in enumerate((0.2, 0.5, 1.0)):
            raw = synthesize_emg(_constant(a), 1.0 / duration, rng=100 + k)
            fractions.append(float(normalise(process(raw), mvc).mean()) / a)
        assert all(0.8 < f < 1.0 for f in fractions), fractions
        assert max(fractions) / min(fractions) < 1.03, fractions


def test_zero_activation_leaves_only_the_noise_floor() -> None:
    duration, floor = 3.0, 0.01
    raw = synthesize_emg(_constant(0.0), 1.0 / duration, rng=5, noise_floor=floor)
    assert _rms(raw) == pytest.approx(floor, rel=1e-9)
    assert float(process(raw).mean()) == pytest.approx(floor * _double_filter_gain(), rel=0.02)
    silent = synthesize_emg(_constant(0.0), 1.0 / duration, rng=5, noise_floor=0.0)
    assert not np.any(silent)


def test_synthetic_emg_follows_the_activation_and_the_seed() -> None:
    # Two muscles, a ramp sampled at 100 Hz: the envelope tracks the interpolated activation.
    act_rate, n = 100.0, 401
    ramp = np.linspace(0.1, 0.9, n)
    act = np.column_stack([ramp, ramp[::-1]])
    raw = synthesize_emg(act, act_rate, rng=np.random.default_rng(7))
    assert raw.shape == (round((n - 1) / act_rate * RATE) + 1, 2)
    env = process(raw)
    t = np.arange(raw.shape[0]) / RATE
    expected = np.interp(t, np.arange(n) / act_rate, ramp) * _double_filter_gain()
    inner = slice(round(0.5 * RATE), round(3.5 * RATE))
    err = env[inner, 0] - expected[inner]
    assert abs(err.mean()) < 0.01 and _rms(err) < 0.1 * expected[inner].mean()

    same = synthesize_emg(act, act_rate, rng=7)
    np.testing.assert_array_equal(raw, same)
    other = synthesize_emg(act, act_rate, rng=8)
    assert not np.allclose(raw, other)
    assert simulated_mvc(rng=3) == simulated_mvc(rng=np.random.default_rng(3))
    assert simulated_mvc(rng=3) != simulated_mvc(rng=4)


def test_synthesize_rejects_bad_activation() -> None:
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        synthesize_emg(np.array([0.2, 1.2]), 1.0, rng=0)
    with pytest.raises(ValueError, match="NaN"):
        synthesize_emg(np.array([0.2, np.nan]), 1.0, rng=0)


# ---------------------------------------------------------------------------------------------
# Normalisation and summaries


def test_summarise_over_cycles_only() -> None:
    duration = 10.0
    n = round(duration * RATE)
    t = np.arange(n) / RATE
    cycles = [(1.0, 2.5), (4.0, 6.0)]
    inside = np.zeros(n, dtype=bool)
    for onset, end in cycles:
        inside |= (t >= onset) & (t < end)
    env = np.where(inside, 1.0, 0.2)
    spike = round(8.0 * RATE)
    env[spike] = 3.0  # outside the cycles: only the whole-trial peak sees it

    in_cycles = summarise(env, rate_hz=RATE, cycles=cycles)
    assert in_cycles == EmgSummary(mean=1.0, peak=1.0)
    whole = summarise(env, rate_hz=RATE)
    cycle_time = sum(end - onset for onset, end in cycles)  # 3.5 s of 10 s
    hand = (cycle_time * 1.0 + (duration - cycle_time) * 0.2) / duration + (3.0 - 0.2) / n
    assert whole.mean == pytest.approx(hand, rel=1e-12)
    assert whole.mean < in_cycles.mean and whole.peak == 3.0

    both = summarise(np.column_stack([env, 2 * env]), rate_hz=RATE, cycles=cycles, names=["a", "b"])
    assert both == {"a": EmgSummary(1.0, 1.0), "b": EmgSummary(2.0, 2.0)}
    shifted = summarise(env, rate_hz=RATE, cycles=[(101.0, 102.5), (104.0, 106.0)], t0_s=100.0)
    assert shifted.mean == pytest.approx(1.0)
    with pytest.raises(ValueError, match="cycles is empty"):
        summarise(env, rate_hz=RATE, cycles=[])
    with pytest.raises(ValueError, match="holds no samples"):
        summarise(env, rate_hz=RATE, cycles=[(20.0, 21.0)])


def test_mvc_and_normalise() -> None:
    # The processed peak of a sine of amplitude A is A/sqrt(2) (away from the ends, where the
    # filter's start-up would add 1-4 %); per muscle for 2-D recordings.
    t = np.arange(round(2.0 * RATE)) / RATE
    sine = np.sin(2 * np.pi * 100.0 * t + 1.5)
    mvc = mvc_from_recording(np.column_stack([0.4 * sine, 2.0 * sine]))
    np.testing.assert_allclose(mvc, np.array([0.4, 2.0]) / math.sqrt(2.0), rtol=1e-3)
    assert isinstance(mvc_from_recording(sine), float)
    env = np.column_stack([np.full(5, 0.1), np.full(5, 1.0)])
    np.testing.assert_allclose(normalise(env, mvc), env / mvc)
    for bad in (0.0, -1.0, np.array([1.0, 0.0])):
        with pytest.raises(ValueError, match="positive"):
            normalise(env, bad)
    with pytest.raises(ValueError, match="flat"):
        mvc_from_recording(np.column_stack([sine, 0.0 * sine]))
    with pytest.raises(ValueError, match="too short"):
        mvc_from_recording(sine[: 2 * DEFAULT_PROCESSING.window_samples])
    with pytest.raises(ValueError, match="shorter than the RMS window"):
        process(sine[: DEFAULT_PROCESSING.window_samples - 1])


def test_invalid_processing_settings() -> None:
    with pytest.raises(ValueError, match="Nyquist"):
        EmgProcessing(rate_hz=800.0)  # 450 Hz above the 400 Hz Nyquist frequency
    with pytest.raises(ValueError, match="Nyquist"):
        EmgProcessing(band_hz=(450.0, 20.0))
    with pytest.raises(ValueError, match=">= 2 samples"):
        EmgProcessing(rms_window_s=0.0005)  # one sample at 2150 Hz
    with pytest.raises(ValueError, match="order"):
        EmgProcessing(order=0)
    assert EmgProcessing(rms_window_s=1.0 / RATE * 2).window_samples == 2


# ---------------------------------------------------------------------------------------------
# Measured EMG from CSV


def _write_csv(path: Path, time_s: np.ndarray, columns: dict[str, np.ndarray]) -> Path:
    data = np.column_stack([time_s, *columns.values()])
    fmt = ["%.7f"] + ["%.9g"] * len(columns)
    header = ",".join(["time_s", *columns])
    np.savetxt(path, data, delimiter=",", header=header, comments="", fmt=fmt)
    return path


def test_csv_round_trip(tmp_path: Path) -> None:
    duration, t0 = 3.0, 12.5
    acts = {"esl_l": 0.3, "bf_r": 0.6}
    gains = {"esl_l": 1.7e-3, "bf_r": 0.4e-3}  # per-electrode gains (V): they must cancel
    raw = synthesize_emg(np.tile(list(acts.values()), (2, 1)), 1.0 / duration, rng=21)
    time_s = t0 + np.arange(raw.shape[0]) / RATE
    trial = _write_csv(
        tmp_path / "trial.csv", time_s, {m: gains[m] * raw[:, j] for j, m in enumerate(acts)}
    )
    mvc_raw = synthesize_emg(np.ones(2), 1.0 / duration, rng=22)  # one MVC signal, both gains
    mvc_file = _write_csv(
        tmp_path / "mvc.csv",
        np.arange(mvc_raw.shape[0]) / RATE,
        {"rf_l": mvc_raw, **{m: gains[m] * mvc_raw for m in acts}},
    )

    frame, rate = read_emg_csv(trial)
    assert rate == pytest.approx(RATE, rel=1e-6)
    assert list(frame.columns) == ["time_s", "esl_l", "bf_r"]

    result = process_emg_csv(trial, mvc=mvc_file)
    assert list(result) == ["esl_l", "bf_r"]
    # gains cancel: the normalised means are in the ratio of the activations
    ratio = result["esl_l"].mean / result["bf_r"].mean
    assert ratio == pytest.approx(acts["esl_l"] / acts["bf_r"], rel=0.02)
    for m, a in acts.items():
        assert 0.8 < result[m].mean / a < 1.0
        assert result[m].peak > result[m].mean
    # the same numbers as the in-memory chain on the unscaled signals
    mvc = mvc_from_recording(mvc_raw)
    direct = summarise(normalise(process(raw), mvc), rate_hz=RATE, names=list(acts))
    for m in acts:
        assert result[m].mean == pytest.approx(direct[m].mean, rel=1e-5)
        assert result[m].peak == pytest.approx(direct[m].peak, rel=1e-5)

    # an MVC mapping (activation 1 has unit RMS, times the gain) and cycles on the file's clock
    by_dict = process_emg_csv(trial, mvc=gains)
    for m, a in acts.items():
        assert by_dict[m].mean == pytest.approx(a * _double_filter_gain(), rel=0.02)
    cycles = process_emg_csv(trial, mvc=gains, cycles=[(t0 + 0.5001, t0 + 1.5001)])
    env = normalise(process(raw), np.ones(2))
    hand = summarise(env, rate_hz=RATE, cycles=[(0.5001, 1.5001)], names=list(acts))
    assert cycles["bf_r"].mean == pytest.approx(hand["bf_r"].mean, rel=1e-5)


def _valid_lines(rate_hz: float = RATE, n: int = 600) -> list[str]:
    raw = synthesize_emg(np.full((2, 2), 0.5), RATE / (n - 1), rng=3)  # n samples
    t = np.arange(n) / rate_hz
    rows = [f"{t[i]:.7f},{raw[i, 0]:.6g},{raw[i, 1]:.6g}" for i in range(n)]
    return ["time_s,esl_l,bf_r", *rows]


def _mutate(kind: str) -> tuple[list[str], str]:
    lines = _valid_lines()
    if kind == "nonuniform":
        t, rest = lines[100].split(",", 1)  # data row 100 (line 101)
        lines[100] = f"{float(t) + 0.05 / RATE:.7f},{rest}"
        return lines, r"not uniformly sampled at row 100 \(line 101\)"
    if kind == "nan":
        t, a, _ = lines[42].split(",")
        lines[42] = f"{t},{a},nan"
        return lines, r"column 'bf_r', row 42 \(line 43\) is missing or NaN"
    if kind == "text":
        t, _, b = lines[7].split(",")
        lines[7] = f"{t},abc,{b}"
        return lines, r"column 'esl_l', row 7 \(line 8\) is not a number"
    if kind == "low_rate":
        return _valid_lines(rate_hz=500.0), r"sampling rate 500 Hz .* too low"
    if kind == "one_row":
        return lines[:2], "at least 2 rows"
    if kind == "time_header":
        return ["t," + lines[0].split(",", 1)[1], *lines[1:]], "must be named 'time_s'"
    raise AssertionError(kind)


@pytest.mark.parametrize(
    "kind", ["nonuniform", "nan", "text", "low_rate", "one_row", "time_header"]
)
def test_bad_csv_raises_naming_the_problem(tmp_path: Path, kind: str) -> None:
    lines, pattern = _mutate(kind)
    path = tmp_path / f"{kind}.csv"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=pattern) as err:
        process_emg_csv(path, mvc={"esl_l": 1.0, "bf_r": 1.0})
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_mvc_file_missing_a_muscle(tmp_path: Path) -> None:
    trial = tmp_path / "trial.csv"
    trial.write_text("\n".join(_valid_lines()) + "\n")
    mvc_file = tmp_path / "mvc.csv"
    mvc_lines = [line.rsplit(",", 1)[0] for line in _valid_lines(n=1200)]  # no bf_r column
    mvc_file.write_text("\n".join(mvc_lines) + "\n")
    with pytest.raises(ValueError, match=r"no MVC for muscle\(s\) bf_r") as err:
        process_emg_csv(trial, mvc=mvc_file)
    assert str(mvc_file) in str(err.value) and str(trial) in str(err.value)
    with pytest.raises(ValueError, match="bf_r"):
        process_emg_csv(trial, mvc={"esl_l": 1.0})


# ---------------------------------------------------------------------------------------------
# Paired normalisation: one MVC and one carrier per subject and muscle (issue 12, part 4)

_NAMES = ["esl_l", "esl_r", "mf_l", "bf_r", "rf_l", "vas_r"]


def _lift_like_activations(seed: int = 0, rate_hz: float = 200.0, duration_s: float = 12.0):
    """Per-muscle levels 0.08-0.38, modulated like repeated lifts (period 3.4 s)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    base = 0.08 + 0.3 * rng.random(len(_NAMES))
    return np.clip(base * (1.0 + 0.8 * np.sin(2 * np.pi * t / 3.4)[:, None] ** 2), 0, 1)


def _reductions(a: dict, b: dict, stat: str) -> np.ndarray:
    """Percent reduction of b vs a per muscle, as stats.reductions_vs_noexo computes it."""
    return np.array([100.0 * (1.0 - b[n][stat] / a[n][stat]) for n in _NAMES])


def test_subject_mvc_is_one_draw_per_subject_and_muscle() -> None:
    from exolift.experiments.biomechanics.emg import subject_mvc, subject_streams

    m1 = subject_mvc(123, _NAMES)
    np.testing.assert_array_equal(m1, subject_mvc(123, _NAMES))  # deterministic
    # keyed by the muscle's name, not its position: reordering changes nobody's MVC
    np.testing.assert_array_equal(subject_mvc(123, _NAMES[::-1]), m1[::-1])
    m2 = subject_mvc(124, _NAMES)
    assert np.all(m1 != m2)  # another subject, other draws
    # the MVC stream is simulated_mvc's input: the same number from the same generator
    assert m1[0] == simulated_mvc(rng=subject_streams(123, _NAMES[0])[0])
    # spread over subjects: the MVC of Gaussian EMG varies by a few percent (docstring of
    # simulated_mvc: s.d. ~0.02-0.03 relative), not by tens of percent and not by zero
    many = np.array([subject_mvc(s, ["esl_l"])[0] for s in range(40)])
    assert 0.005 < many.std(ddof=1) / many.mean() < 0.06
    with pytest.raises(ValueError, match="subject_seed"):
        subject_mvc(-1, _NAMES)
    # memoised per subject: a caller that writes into its copy changes nobody else's
    m1[:] = 0.0
    assert np.all(subject_mvc(123, _NAMES) > 0)
    sos = bandpass_sos()
    sos[:] = 0.0
    np.testing.assert_array_equal(
        bandpass_sos(), signal.butter(4, (20.0, 450.0), "bandpass", fs=EMG_RATE_HZ, output="sos")
    )


def test_trials_of_one_subject_share_the_mvc_whatever_their_trial_seed() -> None:
    from exolift.experiments.biomechanics.emg import subject_mvc
    from exolift.experiments.biomechanics.muscles import emg_proxy

    act, rate = _lift_like_activations(), 200.0
    cyc = [(1.0, 11.0)]
    s1, env1 = emg_proxy(act, rate, _NAMES, seed=1, subject_seed=77, cycles=cyc)
    s2, env2 = emg_proxy(act, rate, _NAMES, seed=2, subject_seed=77, cycles=cyc)
    # same subject, different trial seeds: identical EMG (MVC and carrier are the subject's)
    assert s1 == s2
    np.testing.assert_array_equal(env1, env2)
    # the normalised envelope is the processed EMG over the subject's MVC: at activation 1 in
    # every muscle the envelope sits at the fraction ~0.88 of simulated_mvc (its docstring)
    ones = np.ones((3 * round(rate), len(_NAMES)))
    top, _ = emg_proxy(ones, rate, _NAMES, seed=5, subject_seed=77)
    assert all(0.8 < top[n]["mean"] < 1.0 for n in _NAMES)
    assert all(subject_mvc(77, _NAMES) > 0)
    # another subject: other numbers
    s3, _ = emg_proxy(act, rate, _NAMES, seed=1, subject_seed=78, cycles=cyc)
    assert all(s3[n]["mean"] != s1[n]["mean"] for n in _NAMES)
    with pytest.raises(ValueError, match="muscle names"):
        emg_proxy(act[:, :3], rate, _NAMES, seed=1, subject_seed=77)


def test_identical_activations_give_exactly_zero_reduction_when_paired() -> None:
    """Two conditions of one subject with the same activations: the reduction is exactly 0.

    Before (MVC and carrier drawn per trial from [trial seed, 7]), the same activations in 10
    trials of one subject gave per-muscle mean reductions with s.d. 2.35 pp (median over 34
    muscles, range 1.3-3.6; peak 3.55 pp, 1.8-5.5) against a fixed reference, up to 11 %
    (peak 17 %) in single comparisons: noise of the order of the effects measured. The legacy
    path is kept for callers without a subject seed and checked here to be noisy, so this
    test fails if pairing is lost.
    """
    from exolift.experiments.biomechanics.muscles import emg_proxy

    act, rate, cyc = _lift_like_activations(), 200.0, [(1.0, 11.0)]
    no_exo, _ = emg_proxy(act, rate, _NAMES, seed=11, subject_seed=5, cycles=cyc)
    exo, _ = emg_proxy(act, rate, _NAMES, seed=12, subject_seed=5, cycles=cyc)
    for stat in ("mean", "peak"):
        assert np.all(_reductions(no_exo, exo, stat) == 0.0)
    legacy_a, _ = emg_proxy(act, rate, _NAMES, seed=11, cycles=cyc)
    legacy_b, _ = emg_proxy(act, rate, _NAMES, seed=12, cycles=cyc)
    assert np.abs(_reductions(legacy_a, legacy_b, "mean")).max() > 0.5


def test_paired_reduction_recovers_a_planted_10_percent_drop() -> None:
    """Activations 10 % lower in the exoskeleton condition: paired reductions are 10 % less the
    noise floor's share. With a shared carrier the envelope of ``0.9 a`` is ``sqrt(0.81 a^2 +
    f^2)`` where the other's is ``sqrt(a^2 + f^2)`` (``f`` = 0.01, synthesize_emg's floor),
    so the mean reduction is ``100 (1 - sqrt((0.81 a^2 + f^2) / (a^2 + f^2)))`` for a steady
    ``a``: 9.84-10.00 % here (measured within 0.03 pp of it). Unpaired, the same comparison
    scatters with s.d. 2.5-3.2 pp over subjects."""
    from exolift.experiments.biomechanics.muscles import emg_proxy

    rate, f = 200.0, 0.01
    levels = np.array([0.08, 0.12, 0.2, 0.3, 0.4, 0.6])
    act = np.tile(levels, (round(8 * rate), 1))
    expected = 100 * (1 - np.sqrt((0.81 * levels**2 + f**2) / (levels**2 + f**2)))
    paired, legacy = [], []
    for subject in range(6):
        a, _ = emg_proxy(act, rate, _NAMES, seed=2 * subject, subject_seed=subject)
        b, _ = emg_proxy(0.9 * act, rate, _NAMES, seed=2 * subject + 1, subject_seed=subject)
        paired.append(_reductions(a, b, "mean"))
        a, _ = emg_proxy(act, rate, _NAMES, seed=2 * subject)
        b, _ = emg_proxy(0.9 * act, rate, _NAMES, seed=2 * subject + 1)
        legacy.append(_reductions(a, b, "mean"))
    paired, legacy = np.array(paired), np.array(legacy)
    assert np.abs(paired - expected).max() < 0.1, paired - expected
    assert legacy.std(axis=0, ddof=1).mean() > 1.0  # the unpaired scatter, pp
