"""Surface EMG: a synthetic proxy from muscle activations and the paper's processing chain.

The paper records surface EMG with a Delsys Trigno system at 2150 Hz and processes it with a
Butterworth band-pass (20-450 Hz), full-wave rectification and a 200 ms RMS window, then
normalises each muscle to its maximum voluntary contraction (MVC) and reports the mean and the
peak, over the whole trial or over the lifting cycles only. This module applies the *same*
functions (:func:`process`, :func:`normalise`, :func:`summarise`) to

* simulated EMG, made by :func:`synthesize_emg` from a muscle activation time series (a
  band-limited Gaussian carrier amplitude-modulated by the activation), normalised by
  :func:`simulated_mvc`; and
* measured EMG read from CSV files (:func:`read_emg_csv`, :func:`process_emg_csv`; the format
  is documented in ``docs/emg_csv.md``).

Conventions: time runs along axis 0; a 2-D array is ``(n_samples, n_muscles)``. Randomness
comes only from an explicit seed or :class:`numpy.random.Generator` argument.

Filtering is zero-phase (:func:`scipy.signal.sosfiltfilt`): the Butterworth design is applied
forwards and backwards, so the amplitude response is the *square* of the design's; at the
design corners (-3 dB for one pass) the zero-phase filter is at -6.02 dB (amplitude x 0.5).
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import signal
from scipy.ndimage import uniform_filter1d

from exolift.errors import InvalidInputError

#: Sampling rate of the paper's Delsys Trigno EMG (Hz).
EMG_RATE_HZ = 2150.0

#: Name of the first (time) column of an EMG CSV file.
TIME_COLUMN = "time_s"

#: Relative tolerance on the sample interval of an EMG CSV file.
UNIFORM_TOLERANCE = 0.01


@dataclass(frozen=True)
class EmgProcessing:
    """Settings of the EMG processing chain (the paper's defaults).

    Attributes:
        rate_hz: sampling rate of the raw EMG (Hz).
        band_hz: (low, high) corners of the Butterworth band-pass (Hz); the corners are those of
            one filter pass (-3 dB), so the zero-phase (forward-backward) filter is at -6 dB there.
        order: order of the Butterworth prototype passed to :func:`scipy.signal.butter` (the
            band-pass has ``2 * order`` poles; forward-backward filtering doubles the roll-off).
        rms_window_s: length of the centred RMS window (s); it spans ``round(rms_window_s *
            rate_hz)`` samples (:attr:`window_samples`).

    Raises:
        ValueError: for a non-positive rate, a band not inside (0, Nyquist) or not increasing, an
            order below 1, or a window shorter than 2 samples.
    """

    rate_hz: float = EMG_RATE_HZ
    band_hz: tuple[float, float] = (20.0, 450.0)
    order: int = 4
    rms_window_s: float = 0.2

    def __post_init__(self) -> None:
        rate = float(self.rate_hz)
        if not (math.isfinite(rate) and rate > 0.0):
            raise InvalidInputError(
                f"EmgProcessing: rate_hz must be a positive number, got {rate!r}"
            )
        try:
            low, high = (float(f) for f in self.band_hz)
        except (TypeError, ValueError):
            raise InvalidInputError(
                f"EmgProcessing: band_hz must be two numbers (low_hz, high_hz), got "
                f"{self.band_hz!r}"
            ) from None
        nyquist = rate / 2.0
        if not (0.0 < low < high < nyquist):
            raise InvalidInputError(
                f"EmgProcessing: band_hz=({low:g}, {high:g}) Hz must satisfy 0 < low < high < "
                f"Nyquist = rate_hz/2 = {nyquist:g} Hz; lower the upper corner below {nyquist:g} "
                f"Hz or record at a rate above {2.0 * high:g} Hz"
            )
        if isinstance(self.order, bool) or int(self.order) != self.order or self.order < 1:
            raise InvalidInputError(
                f"EmgProcessing: order must be an integer >= 1, got {self.order!r}"
            )
        window = float(self.rms_window_s)
        n_window = round(window * rate) if math.isfinite(window) else 0
        if n_window < 2:
            raise InvalidInputError(
                f"EmgProcessing: rms_window_s={window!r} s spans {n_window} sample(s) at "
                f"{rate:g} Hz; the RMS window needs >= 2 samples, use rms_window_s >= "
                f"{1.5 / rate:.3g} s (the paper uses 0.2 s)"
            )
        object.__setattr__(self, "rate_hz", rate)
        object.__setattr__(self, "band_hz", (low, high))
        object.__setattr__(self, "order", int(self.order))
        object.__setattr__(self, "rms_window_s", window)

    @property
    def nyquist_hz(self) -> float:
        """Half the sampling rate (Hz)."""
        return self.rate_hz / 2.0

    @property
    def window_samples(self) -> int:
        """Length of the RMS window in samples, ``round(rms_window_s * rate_hz)``."""
        return round(self.rms_window_s * self.rate_hz)


#: The paper's processing settings (2150 Hz, 20-450 Hz, order 4, 200 ms).
DEFAULT_PROCESSING = EmgProcessing()


@dataclass(frozen=True)
class EmgSummary:
    """Mean and peak of a normalised EMG envelope.

    Attributes:
        mean: mean of the envelope over the selected samples (fraction of MVC).
        peak: maximum of the envelope over the selected samples (fraction of MVC).
    """

    mean: float
    peak: float


# ---------------------------------------------------------------------------------------------
# The processing chain


def bandpass_sos(*, processing: EmgProcessing = DEFAULT_PROCESSING) -> np.ndarray:
    """Second-order sections of the Butterworth band-pass design (one pass).

    Args:
        processing: the filter settings.

    Returns:
        The ``(n_sections, 6)`` SOS array; its response (:func:`scipy.signal.sosfreqz`) is -3 dB
        at the corners. :func:`bandpass` applies it forwards and backwards (squared response).
    """
    return _butter_sos(processing).copy()


@functools.lru_cache(maxsize=32)
def _butter_sos(processing: EmgProcessing) -> np.ndarray:
    """The design itself, once per settings (a trial designs it ~100 times otherwise)."""
    return signal.butter(
        processing.order, processing.band_hz, btype="bandpass", fs=processing.rate_hz, output="sos"
    )


def _as_signal(x: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if arr.ndim not in (1, 2):
        raise InvalidInputError(
            f"{name} must have shape (n_samples,) or (n_samples, n_muscles), got {arr.shape}"
        )
    if arr.shape[0] == 0:
        raise InvalidInputError(f"{name} is empty; pass at least one sample")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(
            f"{name} contains NaN or infinite values; clean or interpolate them first"
        )
    return arr


def _padlen(sos: np.ndarray) -> int:
    # sosfiltfilt's default odd-extension length for this design
    n_zeros = min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
    return 3 * (2 * len(sos) + 1 - n_zeros)


def bandpass(x: np.ndarray, *, processing: EmgProcessing = DEFAULT_PROCESSING) -> np.ndarray:
    """Zero-phase Butterworth band-pass along time.

    The design of :func:`bandpass_sos` is applied forwards and backwards
    (:func:`scipy.signal.sosfiltfilt`, odd extension at the ends): no phase lag, amplitude
    response ``|H(f)|**2`` (0 dB in the pass band, -6.02 dB at the corners).

    Args:
        x: raw EMG, shape ``(n,)`` or ``(n, n_muscles)``, sampled at ``processing.rate_hz``.
        processing: the filter settings.

    Returns:
        The filtered EMG, same shape as ``x``.

    Raises:
        ValueError: for a bad shape, non-finite values, or a record too short to filter.
    """
    arr = _as_signal(x, "EMG")
    sos = bandpass_sos(processing=processing)
    padlen = _padlen(sos)
    if arr.shape[0] <= padlen:
        raise InvalidInputError(
            f"EMG record of {arr.shape[0]} samples is too short for the band-pass filter; it "
            f"needs more than {padlen} samples ({padlen / processing.rate_hz * 1e3:.1f} ms at "
            f"{processing.rate_hz:g} Hz)"
        )
    return signal.sosfiltfilt(sos, arr, axis=0)


def rectify(x: np.ndarray) -> np.ndarray:
    """Full-wave rectification, ``|x|``; same shape as ``x``."""
    return np.abs(np.asarray(x, dtype=float))


def moving_rms(x: np.ndarray, *, processing: EmgProcessing = DEFAULT_PROCESSING) -> np.ndarray:
    """RMS over a centred sliding window of ``processing.window_samples`` samples.

    Output sample ``i`` is ``sqrt(mean(x[i - w//2 : i - w//2 + w] ** 2))`` with ``w`` the window
    length (for an even ``w`` the window holds ``w//2`` samples before ``i`` and ``w//2 - 1``
    after). At the ends the record is mirrored (:func:`scipy.ndimage.uniform_filter1d`,
    ``mode='reflect'``, half-sample symmetric). A step of height ``A`` therefore ramps from 0
    to ``A`` (in mean square, linearly) over exactly ``w`` samples.

    Args:
        x: signal, shape ``(n,)`` or ``(n, n_muscles)``.
        processing: gives the window length and rate.

    Returns:
        The RMS envelope, same shape and units as ``x``.
    """
    arr = _as_signal(x, "EMG")
    mean_square = uniform_filter1d(
        arr * arr, size=processing.window_samples, axis=0, mode="reflect"
    )
    return np.sqrt(np.maximum(mean_square, 0.0))  # the running sum can dip a hair below 0


def process(raw: np.ndarray, *, processing: EmgProcessing = DEFAULT_PROCESSING) -> np.ndarray:
    """The paper's chain: band-pass, full-wave rectification, moving RMS.

    Args:
        raw: raw EMG, shape ``(n,)`` or ``(n, n_muscles)``, at ``processing.rate_hz``, in any
            unit (V, mV, or the dimensionless synthetic EMG).

    Returns:
        The RMS envelope in the unit of ``raw``, same shape.

    Raises:
        ValueError: for a bad shape, non-finite values, or a record shorter than the RMS window.
    """
    arr = _as_signal(raw, "EMG")
    n, w = arr.shape[0], processing.window_samples
    if n < w:
        raise InvalidInputError(
            f"EMG record of {n} samples is shorter than the RMS window ({w} samples = "
            f"{processing.rms_window_s:g} s at {processing.rate_hz:g} Hz); pass a longer record"
        )
    return moving_rms(rectify(bandpass(arr, processing=processing)), processing=processing)


def _mvc_peaks(envelope: np.ndarray, processing: EmgProcessing) -> np.ndarray:
    w = processing.window_samples
    n = envelope.shape[0]
    if n <= 2 * w:
        raise InvalidInputError(
            f"MVC recording of {n} samples is too short: the peak is taken more than one RMS "
            f"window ({w} samples) from either end, so it needs > {2 * w} samples "
            f"({2 * w / processing.rate_hz:g} s at {processing.rate_hz:g} Hz); record a few seconds"
        )
    return np.max(envelope[w : n - w], axis=0)


def mvc_from_recording(
    raw_mvc: np.ndarray, *, processing: EmgProcessing = DEFAULT_PROCESSING
) -> float | np.ndarray:
    """The MVC reference: the peak of the processed MVC recording, per muscle.

    The peak is taken over the samples at least one RMS window (``processing.window_samples``)
    from either end of the record, where the envelope is free of the band-pass's start-up
    transients and of the window running off the record (these inflate the peak of a steady
    sine by 1-4 %; inside, the peak is exact to 1e-4).

    Args:
        raw_mvc: raw EMG of an MVC trial, shape ``(n,)`` or ``(n, n_muscles)``, with
            ``n > 2 * processing.window_samples``.
        processing: the processing settings (as for the trials to normalise).

    Returns:
        A float for a 1-D recording, else an array of shape ``(n_muscles,)``, in the unit of
        ``raw_mvc``.

    Raises:
        ValueError: if the recording is too short or a muscle's processed peak is not positive
            (a flat channel).
    """
    peak = _mvc_peaks(process(raw_mvc, processing=processing), processing)
    if np.any(peak <= 0.0):
        flat = np.flatnonzero(np.atleast_1d(peak) <= 0.0).tolist()
        raise InvalidInputError(
            f"MVC recording has a zero processed peak (flat channel(s) {flat}); record a real "
            "maximum voluntary contraction"
        )
    return float(peak) if np.ndim(peak) == 0 else peak


def normalise(envelope: np.ndarray, mvc: float | np.ndarray) -> np.ndarray:
    """Express an envelope as a fraction of MVC, ``envelope / mvc``.

    Args:
        envelope: processed EMG, shape ``(n,)`` or ``(n, n_muscles)``.
        mvc: a scalar, or one value per muscle (shape ``(n_muscles,)``), in the unit of
            ``envelope``.

    Returns:
        The normalised envelope (fraction of MVC), same shape as ``envelope``.

    Raises:
        ValueError: if any MVC is not positive and finite, or its shape does not match.
    """
    env = np.asarray(envelope, dtype=float)
    ref = np.asarray(mvc, dtype=float)
    if not np.all(np.isfinite(ref) & (ref > 0.0)):
        raise InvalidInputError(
            f"MVC must be positive and finite, got {mvc!r}; check the MVC recording"
        )
    if ref.ndim > 1 or (ref.ndim == 1 and (env.ndim != 2 or ref.shape[0] != env.shape[1])):
        raise InvalidInputError(
            f"MVC of shape {ref.shape} does not match the envelope of shape {env.shape}; pass a "
            f"scalar or one value per muscle (column)"
        )
    return env / ref


def _cycle_mask(
    n: int, rate_hz: float, cycles: Sequence[tuple[float, float]], t0_s: float
) -> np.ndarray:
    if len(cycles) == 0:
        raise InvalidInputError(
            "cycles is empty; pass at least one (onset_s, end_s) interval, or cycles=None for "
            "the whole trial"
        )
    t = t0_s + np.arange(n) / rate_hz
    mask = np.zeros(n, dtype=bool)
    for k, cycle in enumerate(cycles):
        onset, end = (float(v) for v in cycle)
        if not (math.isfinite(onset) and math.isfinite(end) and onset < end):
            raise InvalidInputError(
                f"cycle {k} = ({onset!r}, {end!r}) s: need finite onset_s < end_s"
            )
        inside = (t >= onset) & (t < end)
        if not inside.any():
            raise InvalidInputError(
                f"cycle {k} = ({onset:g}, {end:g}) s holds no samples of the record "
                f"({t[0]:g} to {t[-1]:g} s); check the cycle times and t0_s"
            )
        mask |= inside
    return mask


def summarise(
    envelope_normalised: np.ndarray,
    *,
    rate_hz: float,
    cycles: Sequence[tuple[float, float]] | None = None,
    t0_s: float = 0.0,
    names: Sequence[str] | None = None,
) -> EmgSummary | dict[str | int, EmgSummary]:
    """Mean and peak of a normalised envelope over the trial or over the lifting cycles.

    Args:
        envelope_normalised: fraction of MVC, shape ``(n,)`` or ``(n, n_muscles)``.
        rate_hz: its sampling rate (Hz); sample ``i`` is at ``t0_s + i / rate_hz``.
        cycles: ``(onset_s, end_s)`` intervals (s, half-open ``[onset, end)``); only the samples
            inside at least one are used (overlaps count once). ``None``: the whole trial.
        t0_s: time of the first sample (s), the clock the cycles are given in.
        names: column names for a 2-D envelope (default: the column indices).

    Returns:
        An :class:`EmgSummary` for a 1-D envelope, else a dict ``name -> EmgSummary``.

    Raises:
        ValueError: for empty cycles, an interval with no samples, or mismatched ``names``.
    """
    env = _as_signal(envelope_normalised, "envelope")
    if not (math.isfinite(rate_hz) and rate_hz > 0.0):
        raise InvalidInputError(f"rate_hz must be a positive number, got {rate_hz!r}")
    if cycles is not None:
        env = env[_cycle_mask(env.shape[0], rate_hz, cycles, float(t0_s))]
    if env.ndim == 1:
        return EmgSummary(mean=float(env.mean()), peak=float(env.max()))
    keys = list(range(env.shape[1])) if names is None else list(names)
    if len(keys) != env.shape[1]:
        raise InvalidInputError(f"{len(keys)} names given for {env.shape[1]} envelope columns")
    means, peaks = env.mean(axis=0), env.max(axis=0)
    return {
        k: EmgSummary(mean=float(m), peak=float(p))
        for k, m, p in zip(keys, means, peaks, strict=True)
    }


# ---------------------------------------------------------------------------------------------
# Synthetic EMG


def _unit_rms_band_noise(
    rng: np.random.Generator, shape: tuple[int, int], sos: np.ndarray, pad: int
) -> np.ndarray:
    white = rng.standard_normal((shape[0] + 2 * pad, shape[1]))
    band = signal.sosfiltfilt(sos, white, axis=0)[pad : pad + shape[0]]
    return band / np.sqrt(np.mean(band * band, axis=0))


def synthesize_emg(
    activation: np.ndarray,
    activation_rate_hz: float,
    *,
    rng: np.random.Generator | int,
    rate_hz: float = EMG_RATE_HZ,
    noise_floor: float = 0.01,
    band_hz: tuple[float, float] = (20.0, 450.0),
) -> np.ndarray:
    """Synthetic surface EMG from muscle activations (amplitude-modulated band-limited noise).

    The activation is resampled to ``rate_hz`` by linear interpolation and multiplies a Gaussian
    carrier (white noise band-passed to ``band_hz`` with the zero-phase Butterworth filter and
    scaled to unit RMS per muscle), the standard model of the EMG interference pattern; an
    independent unit-RMS band-limited noise times ``noise_floor`` is added. A constant
    activation ``a`` thus gives an EMG of RMS ``sqrt(a**2 + noise_floor**2)``. The carrier's
    power spectrum is ``|H(f)|**4`` (``H`` the one-pass design); :func:`process` band-passes it
    again (``|H|**8``), which keeps a fraction ``sqrt(sum |H|**8 / sum |H|**4)`` of its RMS
    (0.959 for the default band, the energy near the corners), so the processed envelope of a
    constant activation ``a`` averages about ``0.96 a``.

    Args:
        activation: muscle activation in [0, 1], shape ``(n,)`` or ``(n, n_muscles)``, ``n >= 2``.
        activation_rate_hz: its sampling rate (Hz); sample ``i`` is at ``i / activation_rate_hz``.
        rng: a generator, or an integer seed; the same seed gives the same EMG.
        rate_hz: the EMG sampling rate (Hz).
        noise_floor: RMS of the additive noise floor (same unit as the activation).
        band_hz: the carrier's band (Hz).

    Returns:
        Dimensionless EMG of shape ``(m,)`` or ``(m, n_muscles)`` at ``rate_hz``, covering the
        activation's span: ``m = floor((n - 1) / activation_rate_hz * rate_hz) + 1``.

    Raises:
        ValueError: for an activation outside [0, 1], non-finite, too short or badly shaped, a
            non-positive rate, a negative noise floor or a band outside (0, Nyquist).
    """
    act = _as_signal(activation, "activation")
    if act.shape[0] < 2:
        raise InvalidInputError("activation needs at least 2 samples to span a time interval")
    if act.min() < 0.0 or act.max() > 1.0:
        raise InvalidInputError(
            f"activation must lie in [0, 1], got values in [{act.min():g}, {act.max():g}]; "
            "clip or rescale it"
        )
    if not (math.isfinite(activation_rate_hz) and activation_rate_hz > 0.0):
        raise InvalidInputError(f"activation_rate_hz must be positive, got {activation_rate_hz!r}")
    if not (math.isfinite(noise_floor) and noise_floor >= 0.0):
        raise InvalidInputError(f"noise_floor must be >= 0, got {noise_floor!r}")
    settings = EmgProcessing(rate_hz=rate_hz, band_hz=band_hz)  # validates the band
    gen = np.random.default_rng(rng)

    squeeze = act.ndim == 1
    act2 = act[:, None] if squeeze else act
    duration = (act2.shape[0] - 1) / activation_rate_hz
    m = math.floor(duration * settings.rate_hz + 1e-9) + 1
    t_emg = np.arange(m) / settings.rate_hz
    t_act = np.arange(act2.shape[0]) / activation_rate_hz
    envelope = np.column_stack([np.interp(t_emg, t_act, col) for col in act2.T])

    sos = bandpass_sos(processing=settings)
    pad = max(_padlen(sos), round(0.1 * settings.rate_hz))  # keep filter edge effects out
    shape = (m, act2.shape[1])
    emg = envelope * _unit_rms_band_noise(gen, shape, sos, pad)
    emg += noise_floor * _unit_rms_band_noise(gen, shape, sos, pad)
    return emg[:, 0] if squeeze else emg


def simulated_mvc(
    *,
    rng: np.random.Generator | int,
    rate_hz: float = EMG_RATE_HZ,
    duration_s: float = 3.0,
    processing: EmgProcessing = DEFAULT_PROCESSING,
) -> float:
    """MVC of the synthetic EMG: the processed peak of a synthetic trial at activation 1.0.

    Normalising synthetic EMG by this value gives fractions of a simulated maximum voluntary
    contraction, as the paper normalises measured EMG. Because the peak of a 200 ms RMS of
    Gaussian EMG exceeds its mean by a few standard deviations (relative s.d. about
    ``1 / (2 sqrt(bandwidth * window))``, ~5 %), the 3 s MVC is about 1.14 times the mean
    envelope at activation 1 and a constant activation ``a`` normalises to about ``0.88 a``
    (s.d. ~0.02 a over seeds), as with real MVC normalisation.

    Args:
        rng: a generator, or an integer seed.
        rate_hz: the EMG sampling rate (Hz); must equal ``processing.rate_hz``.
        duration_s: length of the MVC trial (s).
        processing: the processing settings (its band is also the carrier's).

    Returns:
        The MVC (dimensionless, the unit of :func:`synthesize_emg`).
    """
    if not math.isclose(rate_hz, processing.rate_hz, rel_tol=1e-9):
        raise InvalidInputError(
            f"rate_hz={rate_hz:g} Hz differs from processing.rate_hz={processing.rate_hz:g} Hz; "
            "pass processing=EmgProcessing(rate_hz=...) with the same rate"
        )
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise InvalidInputError(f"duration_s must be positive, got {duration_s!r}")
    raw = synthesize_emg(
        np.ones(2), 1.0 / duration_s, rng=rng, rate_hz=rate_hz, band_hz=processing.band_hz
    )
    return float(mvc_from_recording(raw, processing=processing))


#: Stream tag of the simulated EMG in a subject's seed sequence (``[subject_seed, 7, muscle, k]``).
SUBJECT_EMG_STREAM = 7


def subject_streams(
    subject_seed: int, name: str
) -> tuple[np.random.Generator, np.random.Generator]:
    """The two random streams of one subject's muscle: ``(mvc, carrier)``.

    Seeded from ``[subject_seed, 7, crc32(name), 0 | 1]`` only, so they depend on the subject
    and the muscle, never on the trial: every trial of a subject gets the same MVC and the same
    EMG carrier and noise floor per muscle, and its reductions vs the same subject's
    no-exoskeleton trial are paired (the paper normalises each subject once, from one MVC
    session). The muscle's name, not its index, keys the stream: adding or reordering muscles
    changes no other muscle's numbers.
    """
    seed = _seed(subject_seed, "subject_seed")
    key = zlib.crc32(str(name).encode())
    return (
        np.random.default_rng([seed, SUBJECT_EMG_STREAM, key, 0]),
        np.random.default_rng([seed, SUBJECT_EMG_STREAM, key, 1]),
    )


def subject_mvc(
    subject_seed: int, names: Sequence[str], *, processing: EmgProcessing = DEFAULT_PROCESSING
) -> np.ndarray:
    """One simulated MVC per muscle of a subject (:func:`simulated_mvc` on the subject's MVC
    stream of :func:`subject_streams`): the same in all that subject's trials, so computed
    once per subject in a process (memoised: a campaign worker's later trials of the subject
    reuse it)."""
    return _subject_mvc(_seed(subject_seed, "subject_seed"), tuple(names), processing).copy()


@functools.lru_cache(maxsize=64)
def _subject_mvc(subject_seed: int, names: tuple[str, ...], processing: EmgProcessing):
    return np.array(
        [
            simulated_mvc(rng=subject_streams(subject_seed, n)[0], processing=processing)
            for n in names
        ]
    )


def _seed(value, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise InvalidInputError(
            f"{key} = {value!r} is not a non-negative integer seed; pass e.g. "
            "TrialSpec.motion_seed (from the subject's id and body)"
        )
    return int(value)


# ---------------------------------------------------------------------------------------------
# Measured EMG from CSV (format: docs/emg_csv.md)


def read_emg_csv(
    path: str | Path, *, processing: EmgProcessing | None = None
) -> tuple[pd.DataFrame, float]:
    """Read a raw EMG CSV file (``time_s`` then one column per muscle).

    Args:
        path: the CSV file.
        processing: only its upper band corner is used, to check the sampling rate (default
            450 Hz: the rate must exceed 900 Hz).

    Returns:
        ``(frame, rate_hz)``: a float64 DataFrame with the ``time_s`` column then the muscles in
        file order, and the sampling rate inferred from ``time_s`` (Hz).

    Raises:
        ValueError: one line naming the file, the row/column and the fix, for an unreadable or
            ragged file, a bad header, fewer than 2 rows, non-numeric or missing cells, NaN or
            infinite values, a non-uniform or non-increasing ``time_s``, or too low a rate.
    """
    path = Path(path)
    high_hz = (processing or DEFAULT_PROCESSING).band_hz[1]
    try:
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
    except OSError as err:
        raise InvalidInputError(f"{path}: cannot read the EMG CSV ({err.strerror})") from None
    rows = [r for r in rows if any(c.strip() for c in r)]  # blank lines carry nothing
    if not rows:
        raise InvalidInputError(
            f"{path}: empty file; write a header row 'time_s,<muscle>,...' and data"
        )
    header = [c.strip() for c in rows[0]]
    if not header or header[0] != TIME_COLUMN:
        raise InvalidInputError(
            f"{path}: the first column must be named '{TIME_COLUMN}', got "
            f"'{header[0] if header else ''}'; write the header 'time_s,<muscle>,...'"
        )
    if len(header) < 2:
        raise InvalidInputError(
            f"{path}: no muscle columns; add one column per muscle after time_s"
        )
    for j, name in enumerate(header):
        if not name:
            raise InvalidInputError(f"{path}: column {j + 1} has an empty name; name every column")
        if header.index(name) != j:
            raise InvalidInputError(
                f"{path}: column '{name}' appears twice; give each muscle one column"
            )
    data = rows[1:]
    if len(data) < 2:
        raise InvalidInputError(
            f"{path}: {len(data)} data row(s); an EMG record needs at least 2 rows (and in "
            "practice a few seconds)"
        )
    for i, row in enumerate(data):
        if len(row) != len(header):
            raise InvalidInputError(
                f"{path}: row {i + 1} (line {i + 2}) has {len(row)} cells, the header has "
                f"{len(header)}; write one value per column"
            )
    cells = np.array(data, dtype=object)
    values = np.empty(cells.shape, dtype=float)
    for j, name in enumerate(header):
        column = pd.Series(cells[:, j]).str.strip()
        numeric = pd.to_numeric(column, errors="coerce").to_numpy(dtype=float)
        bad = ~np.isfinite(numeric)
        if bad.any():
            i = int(np.argmax(bad))
            cell = column.iloc[i]
            if cell == "" or cell.lower() in ("nan", "na", "null", "none"):
                problem = "is missing or NaN"
            elif np.isinf(numeric[i]):
                problem = "is infinite"
            else:
                problem = f"is not a number ({cell!r})"
            raise InvalidInputError(
                f"{path}: column '{name}', row {i + 1} (line {i + 2}) {problem}; every cell must "
                "be a finite number (interpolate or drop bad samples)"
            )
        values[:, j] = numeric

    time = values[:, 0]
    dt = np.diff(time)
    if np.any(dt <= 0.0):
        i = int(np.argmax(dt <= 0.0)) + 1
        raise InvalidInputError(
            f"{path}: time_s does not increase at row {i + 1} (line {i + 2}): {time[i - 1]:.9g} "
            f"-> {time[i]:.9g} s; sort the rows and remove duplicate time stamps"
        )
    mean_dt = (time[-1] - time[0]) / (len(time) - 1)
    off = np.abs(dt - mean_dt) > UNIFORM_TOLERANCE * mean_dt
    if off.any():
        i = int(np.argmax(off)) + 1
        raise InvalidInputError(
            f"{path}: time_s is not uniformly sampled at row {i + 1} (line {i + 2}): step "
            f"{dt[i - 1]:.6g} s vs mean {mean_dt:.6g} s (> {UNIFORM_TOLERANCE:.0%} off); "
            "resample to a uniform rate, fill gaps, and write time_s with >= 6 decimals"
        )
    rate_hz = 1.0 / mean_dt
    if rate_hz <= 2.0 * high_hz:
        raise InvalidInputError(
            f"{path}: sampling rate {rate_hz:.6g} Hz (from time_s) is too low; it must exceed "
            f"2 x {high_hz:g} Hz = {2.0 * high_hz:g} Hz for the band-pass, record at >= 2 kHz "
            f"(the paper: {EMG_RATE_HZ:g} Hz)"
        )
    return pd.DataFrame(values, columns=header), rate_hz


def _processed_channels(
    path: Path, processing: EmgProcessing | None
) -> tuple[pd.DataFrame, float, EmgProcessing, np.ndarray]:
    frame, rate_hz = read_emg_csv(path, processing=processing)
    settings = dataclasses.replace(processing or DEFAULT_PROCESSING, rate_hz=rate_hz)
    raw = frame.drop(columns=TIME_COLUMN).to_numpy()
    try:
        envelope = process(raw, processing=settings)
    except ValueError as err:
        raise InvalidInputError(f"{path}: {err}") from None
    return frame, rate_hz, settings, envelope


def mvc_from_csv(path: str | Path, *, processing: EmgProcessing | None = None) -> dict[str, float]:
    """MVC per muscle from an MVC recording CSV (same format): the processed peak of each column.

    Args:
        path: the MVC CSV file.
        processing: band, order and window (the rate is the file's own).

    Returns:
        ``muscle -> MVC`` in the file's unit.

    Raises:
        ValueError: for a bad file (see :func:`read_emg_csv`) or a flat (zero) channel.
    """
    path = Path(path)
    frame, _, settings, envelope = _processed_channels(path, processing)
    try:
        peaks = _mvc_peaks(envelope, settings)
    except ValueError as err:
        raise InvalidInputError(f"{path}: {err}") from None
    names = list(frame.columns[1:])
    for name, peak in zip(names, peaks, strict=True):
        if not peak > 0.0:
            raise InvalidInputError(
                f"{path}: MVC column '{name}' is flat (zero processed peak); record a real "
                "maximum voluntary contraction for this muscle"
            )
    return {name: float(p) for name, p in zip(names, peaks, strict=True)}


def process_emg_csv(
    path: str | Path,
    *,
    mvc: Mapping[str, float] | str | Path,
    cycles: Sequence[tuple[float, float]] | None = None,
    processing: EmgProcessing | None = None,
) -> dict[str, EmgSummary]:
    """Process a measured EMG CSV like the paper: envelope, MVC normalisation, mean and peak.

    Args:
        path: the trial's raw EMG CSV (format: ``docs/emg_csv.md``).
        mvc: ``muscle -> MVC`` in the trial file's unit, or the path of an MVC CSV file whose
            processed peak per column is that muscle's MVC (its muscles must include the
            trial's; extra ones are ignored).
        cycles: ``(onset_s, end_s)`` lifting cycles on the file's ``time_s`` clock, or ``None``
            for the whole trial.
        processing: band, order and window (default: the paper's); ``rate_hz`` is ignored,
            each file's rate is inferred from its ``time_s``.

    Returns:
        ``muscle -> EmgSummary`` (fractions of MVC), in the file's column order.

    Raises:
        ValueError: one line naming the file, the column/row and the fix, for a bad file, a
            muscle without an MVC, a non-positive MVC, or bad cycles.
    """
    path = Path(path)
    frame, rate_hz, _, envelope = _processed_channels(path, processing)
    names = list(frame.columns[1:])
    if isinstance(mvc, str | Path):
        source = f"MVC file {Path(mvc)}"
        reference = mvc_from_csv(mvc, processing=processing)
    else:
        source = "the mvc mapping"
        reference = dict(mvc)
    missing = [n for n in names if n not in reference]
    if missing:
        raise InvalidInputError(
            f"{source} has no MVC for muscle(s) {', '.join(missing)} of {path}; add "
            f"{'those columns' if isinstance(mvc, str | Path) else 'those keys'} (have: "
            f"{', '.join(map(str, reference)) or 'none'})"
        )
    ref = np.array([float(reference[n]) for n in names])
    for name, value in zip(names, ref, strict=True):
        if not (math.isfinite(value) and value > 0.0):
            raise InvalidInputError(f"{source}: MVC of '{name}' is {value:g}; it must be positive")
    normalised = normalise(envelope, ref)
    try:
        result = summarise(
            normalised,
            rate_hz=rate_hz,
            cycles=cycles,
            t0_s=float(frame[TIME_COLUMN].iloc[0]),
            names=names,
        )
    except ValueError as err:
        raise InvalidInputError(f"{path}: {err}") from None
    return result  # type: ignore[return-value]
