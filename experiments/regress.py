"""``exolift regress``: a fixed, seeded trial set compared with a stored reference.

A lab's CI guard for its controller (docs/regress.md). The trial set (:data:`DEFAULT_TRIALS`)
runs with the controller under test, every scalar of each trial is extracted
(:func:`trial_values`), and each is compared with the value stored in a reference file
(default ``regress.json``) under a per-metric tolerance (:func:`tolerance`); what moved
beyond its tolerance is a regression.

The default trial set (13 trials, 113-159 s of CPU: 1-1.5 min on 2 idle cores, 2 workers):

* eight baseline trials (stoop lifting, one lifting cycle in an 8 s acquisition: the golden
  and safety-case trial's length, :mod:`experiments.safety`): condition ``strong`` at 5, 10
  and 15 kg for virtual subjects 0 and 1 of the cohort (cohort seed 0), and conditions
  ``low`` and ``medium`` at 10 kg for subject 0 (the three levels of the payload policy);
* two validation trials of subject 0, one round (each of the three boxes lifted once):
  ``adaptive`` with the oracle perception, and ``static``;
* three short fault trials of the safety case (:func:`experiments.safety.fault_spec` and its
  trial: the mean subject, 10 kg, 8 s, seed 7): ``sea_encoder`` ``sign_flip`` and
  ``imu_gyro`` ``stuck`` (strong assistance), ``perception_link`` ``disconnect`` (adaptive,
  oracle perception).

Seeds are those a campaign with seed 0 gives the same trial
(:func:`experiments.campaign.design.trial_seed`), the fault trials keep the safety case's.
Each trial runs in a spawned worker with one BLAS thread, so the numbers do not depend on
the worker count or on the machine's core count.

What is compared per trial (keys of :func:`trial_values`):

* ``metrics.*``: every scalar of ``summary.json`` ``metrics`` (``metrics.emg.esl_l.mean``,
  ``metrics.l5s1_moment_peak_nm``, ``metrics.lift_cycles[0].onset_s``, ...);
* ``perception.*`` (adaptive trials): the accuracy and each decision's classes and time;
* ``faults.*``: the detections (count, whether any, the first one's time, latency, monitor
  and reaction; in a fault trial those from the fault's start on, as in the safety case),
  and the time spent at each safety limit (``faults.limit.<cause>.ticks`` / ``.episodes``);
* ``fault.*`` (fault trials): the peak and reverse hip torque from the fault's start to 0.5 s
  after its end (the safety case's window);
* ``ts.<column>.<stat>``: summaries of the full-rate ``timeseries.parquet`` columns
  :data:`SERIES` (mean, rms, min, max, the 1/5/25/50/75/95/99 % quantiles and the mean
  absolute step between ticks, which follows the trace's shape).

Tolerances (:data:`DEFAULT_TOLERANCES`, first matching pattern wins; a reference file's
``tolerances`` are tried first): a value passes when ``|now - ref| <= abs + rel * scale``,
``scale = |ref|`` (for a time-series statistic: the larger of ``|ref|`` and the series'
reference peak magnitude, as tests/test_golden.py scales its traces; for the reserve torques
of the static optimisation: the largest reserve, :data:`GROUP_SCALES`). A reference recorded
with ``--update`` also holds a measured noise floor (:data:`NUDGES_M`, :func:`noise_floor`):
a value may move up to ``NOISE_FACTOR`` times the largest move that nudging the pelvis by
1e-12 m gave its key, where that is more than its rule.
"""

from __future__ import annotations

import datetime as _dt
import fnmatch
import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from exolift.errors import ExoliftError, InvalidInputError

#: Version of the reference file's layout (raise it when a key changes meaning).
SCHEMA_VERSION = 1
#: The identifying key of a reference file exolift wrote: ``"written_by": WRITER``.
WRITER = "exolift regress"
DEFAULT_REFERENCE = Path("regress.json")
#: Worker processes of the default run (the 2 cores of a CI runner).
DEFAULT_WORKERS = 2


class RegressError(ExoliftError):
    """A reference that cannot be used, or a trial set that does not match it (exit 2)."""


class RegressInputError(RegressError, InvalidInputError):
    """A regress setting of the wrong type or out of its range."""


# ---------------------------------------------------------------------------------------------
# The trial set


@dataclass(frozen=True)
class RegressTrial:
    """One trial of the set.

    ``subject``: the cohort's subject number (``None``: the safety case's mean subject, used by
    the fault trials). ``fault``: ``(target, kind)`` of a safety-case fault
    (:func:`experiments.safety.fault_spec`), or ``None``. The motion is shortened to
    ``cycles`` lifting cycles in ``duration_s`` (baseline) or ``rounds`` rounds (validation).
    """

    name: str
    protocol: str
    condition: str
    payload_kg: float | None = None
    subject: int | None = 0
    seed: int = 0
    perception: str | None = None
    fault: tuple[str, str] | None = None
    cycles: int = 1
    duration_s: float = 8.0
    rounds: int = 1

    def as_dict(self) -> dict:
        d = asdict(self)
        d["fault"] = None if self.fault is None else list(self.fault)
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> RegressTrial:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise RegressError(
                f"trial {d.get('name', '?')!r}: unknown key(s) {', '.join(unknown)}; "
                f"use {', '.join(sorted(names))}"
            )
        kw = dict(d)
        if kw.get("fault") is not None:
            kw["fault"] = tuple(kw["fault"])
        return cls(**kw)


def _baseline(subject: int, payload_kg: float, condition: str = "strong") -> RegressTrial:
    from exolift.experiments.campaign.design import trial_id, trial_seed

    return RegressTrial(
        name=trial_id("baseline", subject, condition, payload_kg),
        protocol="baseline",
        condition=condition,
        payload_kg=payload_kg,
        subject=subject,
        seed=trial_seed(0, "baseline", subject, condition, payload_kg),
    )


def _validation(subject: int, condition: str = "adaptive") -> RegressTrial:
    from exolift.experiments.campaign.design import trial_id, trial_seed

    return RegressTrial(
        name=trial_id("validation", subject, condition, None),
        protocol="validation",
        condition=condition,
        subject=subject,
        seed=trial_seed(0, "validation", subject, condition, None),
        perception="oracle" if condition == "adaptive" else None,
    )


def _fault(target: str, kind: str) -> RegressTrial:
    from exolift.controllers.faults import PERCEPTION_TARGETS

    perc = target in PERCEPTION_TARGETS
    return RegressTrial(
        name=f"fault-{target}-{kind}",
        protocol="baseline",
        condition="adaptive" if perc else "strong",
        payload_kg=10.0,
        subject=None,
        seed=7,
        perception="oracle",
        fault=(target, kind),
    )


def default_trials() -> tuple[RegressTrial, ...]:
    """The documented default set (see the module's docstring)."""
    return (
        *(_baseline(s, kg) for s in (0, 1) for kg in (5.0, 10.0, 15.0)),
        _baseline(0, 10.0, "low"),
        _baseline(0, 10.0, "medium"),
        _validation(0, "adaptive"),
        _validation(0, "static"),
        _fault("sea_encoder", "sign_flip"),
        _fault("imu_gyro", "stuck"),
        _fault("perception_link", "disconnect"),
    )


def quick_trials() -> tuple[RegressTrial, ...]:
    """``--quick``: one baseline trial (subject 0, strong, 10 kg, 8 s): a smoke test, not a
    guard (tests, a first try of a new controller)."""
    return (_baseline(0, 10.0),)


DEFAULT_TRIALS = "default"
TRIAL_SETS: dict[str, Callable[[], tuple[RegressTrial, ...]]] = {
    "default": default_trials,
    "quick": quick_trials,
}


def trial_inputs(trial: RegressTrial, opts, spec_settings: Mapping | None = None):
    """The :class:`TrialSpec` and :class:`TrialOptions` of ``trial`` on top of ``opts`` (the
    ``--config``'s options) and ``spec_settings`` (the ``--config``'s spec fields)."""
    from exolift.experiments import safety
    from exolift.experiments.campaign.cohort import virtual_subject
    from exolift.experiments.trial.spec import TrialSpec
    from exolift.sim.motion import MotionParams

    settings = dict(spec_settings or {})
    motion = settings.pop("motion", None) or MotionParams()
    motion = replace(motion, cycles=trial.cycles, duration_s=trial.duration_s, rounds=trial.rounds)
    if trial.subject is None:
        subject = safety._spec(trial.condition).subject
    else:
        subject = virtual_subject(trial.subject, cohort_seed=0)
    spec = TrialSpec(
        protocol=trial.protocol,
        condition=trial.condition,
        payload_kg=10.0 if trial.payload_kg is None else float(trial.payload_kg),
        subject=subject,
        seed=trial.seed,
        motion=motion,
        **settings,
    )
    changes: dict = {"faults": ()}
    if trial.perception is not None:
        changes["perception"] = trial.perception
    if trial.fault is not None:
        changes["faults"] = (safety.fault_spec(*trial.fault),)
    return spec, replace(opts, **changes)


# ---------------------------------------------------------------------------------------------
# What is compared

#: The time series summarised (``tau_ref_limited_nm`` is the torque reference the SEA loop
#: tracks, after the watchdog and the limits).
SERIES = (
    "tau_cmd_nm",
    "tau_ref_limited_nm",
    "exo_hip_torque_nm",
    "tau_spring_nm",
    "motor_current_a",
    "theta_est_rad",
    "dtheta_est_rad_s",
    "ddtheta_est_rad_s2",
    "l5s1_moment_nm",
)
QUANTILES = (0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99)


def series_stats(x: np.ndarray) -> dict[str, float | None]:
    """mean, rms, min, max, the :data:`QUANTILES` (``p01`` ... ``p99``) and ``mad_step`` (the
    mean absolute step between ticks) over the finite samples; ``None`` for all if none."""
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    names = ["mean", "rms", "min", "max", *(f"p{round(q * 100):02d}" for q in QUANTILES)]
    names.append("mad_step")
    if x.size == 0:
        return dict.fromkeys(names)
    qs = np.quantile(x, QUANTILES)
    vals = [np.mean(x), np.sqrt(np.mean(x * x)), np.min(x), np.max(x), *qs]
    vals.append(np.mean(np.abs(np.diff(x))) if x.size > 1 else 0.0)
    return {n: float(v) for n, v in zip(names, vals, strict=True)}


def _flatten(prefix: str, obj, out: dict) -> None:
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            _flatten(f"{prefix}.{k}", v, out)
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            _flatten(f"{prefix}[{i}]", v, out)
    elif obj is None or isinstance(obj, bool | str):
        out[prefix] = obj
    elif isinstance(obj, np.bool_):
        out[prefix] = bool(obj)
    elif isinstance(obj, int | np.integer):
        out[prefix] = int(obj)
    elif isinstance(obj, float | np.floating):
        v = float(obj)
        out[prefix] = v if math.isfinite(v) else None
    # anything else (arrays, objects) is not a scalar of the summary


def trial_values(run: Mapping, fault=None) -> dict:
    """Every compared scalar of one trial's ``run`` (:func:`run_trial`'s result), by key.

    ``fault``: the :class:`FaultSpec` injected (its window and detections), or ``None``.
    """
    summary, ts = run["summary"], run["timeseries"]
    out: dict = {}
    _flatten("metrics", summary.get("metrics", {}), out)
    perc = summary.get("perception")
    if perc:
        out["perception.accuracy"] = perc.get("accuracy")
        out["perception.lifts"] = perc.get("lifts")
        decisions = perc.get("decisions", [])
        out["perception.decisions"] = len(decisions)
        for i, d in enumerate(decisions):
            for k in ("box_id", "predicted_class", "decided_at_s", "correct_before_onset"):
                _flatten(f"perception.decisions[{i}].{k}", d.get(k), out)
    out.update(fault_values(summary.get("faults", []), fault))
    if fault is not None:
        t, tau = np.asarray(ts["time_s"]), np.asarray(ts["exo_hip_torque_nm"])
        w = (t >= fault.start_s) & (t <= fault.end_s + 0.5)
        out["fault.peak_torque_nm"] = float(np.max(np.abs(tau[w]))) if w.any() else None
        out["fault.reverse_torque_nm"] = float(max(0.0, -np.min(tau[w]))) if w.any() else None
    for col in SERIES:
        if col in ts:
            for stat, v in series_stats(ts[col]).items():
                out[f"ts.{col}.{stat}"] = v
    return out


def fault_values(records: Iterable[Mapping], fault=None) -> dict:
    """The detections and limit episodes of a trial's ``summary["faults"]`` records.

    With ``fault``, only detections from its start on count (as in the safety case).
    """
    records = list(records)
    t0 = -math.inf if fault is None else fault.start_s - 1e-9
    dets = sorted(
        (r for r in records if r.get("kind") == "detection" and r.get("time_s", 0.0) >= t0),
        key=lambda r: r["time_s"],
    )
    first = dets[0] if dets else {}
    out: dict = {
        "faults.detections": len(dets),
        "faults.detected": bool(dets),
        "faults.first.time_s": first.get("time_s"),
        "faults.first.latency_s": first.get("latency_s"),
        "faults.first.monitor": first.get("monitor"),
        "faults.first.reaction": first.get("reaction"),
    }
    for r in records:
        if r.get("kind") == "limit":
            cause = r.get("cause", "?")
            for k in ("ticks", "episodes"):
                key = f"faults.limit.{cause}.{k}"
                out[key] = out.get(key, 0) + int(r.get(k) or 0)
    return out


# ---------------------------------------------------------------------------------------------
# Tolerances


@dataclass(frozen=True)
class Tolerance:
    """``|now - ref| <= abs + rel * scale``; ``exact``: values must be equal."""

    abs: float = 0.0
    rel: float = 0.0
    exact: bool = False

    def bound(self, scale: float) -> float:
        return self.abs + self.rel * scale

    def text(self) -> str:
        if self.exact:
            return "exact"
        parts = []
        if self.rel:
            parts.append(f"rel {self.rel:.0e}")
        if self.abs:
            parts.append(f"abs {self.abs:.0e}")
        return " + ".join(parts) or "0"


#: Relative tolerance of the continuous quantities. Bitwise equality holds on one machine
#: (same seed, same numbers), but not across CPUs and library builds: SIMD paths of numpy's
#: exp/sin/sum, OpenBLAS kernels chosen at run time, and MuJoCo's own arithmetic differ by a
#: few ulp (1e-16 relative), and a closed loop with contacts, a 1 kHz SEA loop, a
#: disturbance observer and static optimisation amplifies them over thousands of ticks. The
#: golden trial (tests/test_golden.py) is held to 1e-4 on the same ground; here 1e-4 is kept
#: and checked against a run with other numpy SIMD and OpenBLAS kernels (docs/regress.md:
#: the largest move, an EMG peak through the static optimisation, was 1.5e-3 of its
#: tolerance), while a 10 % change of k_theta moves tau_cmd's peak by 540x and the back EMG
#: by 28x theirs. 1e-6 would leave 7x of margin where MuJoCo's own arithmetic (not varied in
#: that run) may differ too; 1e-3 would let a few-percent change of a small signal pass.
REL = 1e-4

#: The measured noise floor (docs/regress.md "Noise floor"). ``--update`` runs the set again
#: once per nudge of :data:`NUDGES_M`: the pelvis raised by that much at the first step, a
#: state change far below anything physical but above rounding. For each metric key, the
#: largest move any nudge gave in any trial, relative to the value's scale
#: (:func:`scale_for`), is stored in the reference's ``noise.relative``; a value then passes
#: within ``max(rule, NOISE_FACTOR x relative noise x scale)``. Pooled over the trials
#: because whether a given trial's trace happens to diverge under one nudge is chance; the
#: mechanism is the same in all of them.
#:
#: Why: the closed loop amplifies last-bit differences through its discrete parts (encoder
#: counts, Coulomb friction's sign, the watchdog's and the gates' timing). When the human's
#: drive moved to compiled kernels (issue 15; 2e-11 relative per tick at most) the motor
#: current's extremes and quantiles moved by up to 279x the 1e-4 rule, and a CPU or a MuJoCo
#: build with other rounding may do the same. Measured on the velocity-only example's default
#: set (docs/regress.md): against one nudge's pooled noise the kernels' moves were at most
#: 5.3x it. The rule alone still holds every value no nudge moves.
NUDGES_M = (1e-12, -3e-12)
#: How many times its measured relative noise a value may move.
NOISE_FACTOR = 8.0


class Nudge:
    """A trial observer that raises the pelvis by ``dz`` metres once, at the first step."""

    def __init__(self, dz: float) -> None:
        self.dz = float(dz)
        self.done = False

    def before_step(self, trial) -> None:
        if not self.done and trial.k == 0:
            trial.data.qpos[trial.scene.root_qadr + 2] += self.dz
            self.done = True


def noise_floor(
    nominal: Mapping[str, Mapping], nudged: Sequence[Mapping[str, Mapping]], rules=None
) -> dict:
    """The noise floor of ``nominal`` (trial -> key -> value) from the ``nudged`` runs of the
    same set: ``{"relative": {key: largest |nudged - nominal| / scale over the trials and
    runs}, "absolute": {key: largest move of a value whose scale is 0}, "unstable":
    ["trial/key" of values held exactly (strings, classes, counts) that a nudge changed]}``;
    keys no nudge moved are left out (their noise is 0)."""
    rules = DEFAULT_TOLERANCES if rules is None else rules
    rel: dict[str, float] = {}
    absolute: dict[str, float] = {}
    unstable: set[str] = set()
    for run in nudged:
        for trial, vals in nominal.items():
            other = run.get(trial, {})
            for key, v in vals.items():
                w = other.get(key)
                if not (_is_num(v) and _is_num(w)):
                    if v != w or type(v) is not type(w):
                        unstable.add(f"{trial}/{key}")
                    continue
                d = abs(float(w) - float(v))
                if d == 0.0:
                    continue
                if tolerance(trial, key, rules).exact:
                    unstable.add(f"{trial}/{key}")
                    continue
                scale = scale_for(key, float(v), vals)
                if scale > 0.0:
                    rel[key] = max(rel.get(key, 0.0), d / scale)
                else:
                    absolute[key] = max(absolute.get(key, 0.0), d)
    return {
        "relative": dict(sorted(rel.items())),
        "absolute": dict(sorted(absolute.items())),
        "unstable": sorted(unstable),
    }


def noise_bound(key: str, scale: float, noise: Mapping | None) -> float:
    """``NOISE_FACTOR`` x the measured noise of ``key`` at ``scale`` (0 without a floor)."""
    if not noise:
        return 0.0
    r = noise.get("relative", {}).get(key, 0.0)
    a = noise.get("absolute", {}).get(key, 0.0)
    return NOISE_FACTOR * max(float(r) * scale, float(a))


def _bounds(tol: Tolerance, key: str, ref, ref_values: Mapping, noise) -> tuple[float, float]:
    """A numeric value's bound under its rule ``tol`` and under its noise floor
    (:func:`noise_bound`), both at its :func:`scale_for`."""
    scale = scale_for(key, float(ref), ref_values)
    return tol.bound(scale), noise_bound(key, scale, noise)


def noise_summary(noise: Mapping, values: Mapping, rules=None) -> str:
    """What the nudges moved, in a few lines: how many values their noise puts beyond their
    rule (those that only the noise floor holds), the worst of those, and the values held
    exactly that a nudge changed (a check of those may fail on another machine)."""
    rules = DEFAULT_TOLERANCES if rules is None else rules
    beyond = []
    n = 0
    for trial, vals in values.items():
        for key, v in vals.items():
            n += 1
            if not _is_num(v):
                continue
            tol = tolerance(trial, key, rules)
            if tol.exact:
                continue
            bound, floor = _bounds(tol, key, v, vals, noise)
            floor /= NOISE_FACTOR
            if floor > bound:
                beyond.append((floor / bound if bound else math.inf, f"{trial}/{key}"))
    nudges = ", ".join(f"{z:g}" for z in NUDGES_M)
    lines = [
        f"noise floor (pelvis nudged by {nudges} m): {len(noise['relative'])} metric keys "
        f"moved; {len(beyond)} of {n} values move beyond their rule (held at "
        f"{NOISE_FACTOR:g}x their noise)"
    ]
    if beyond:
        ratio, key = max(beyond)
        lines.append(f"  largest: {key}, its noise {ratio:.3g}x its rule")
    unstable = noise["unstable"]
    if unstable:
        lines.append(
            f"  {len(unstable)} value(s) held exactly changed when nudged (may differ on "
            f"another machine): {', '.join(unstable[:6])}" + (" ..." if len(unstable) > 6 else "")
        )
    return "\n".join(lines)


#: (pattern, tolerance), first match wins; patterns are :mod:`fnmatch` patterns on the
#: metric key (``ts.tau_cmd_nm.max``) or on ``trial/key``. Strings, booleans and ``None``
#: are always compared exactly.
DEFAULT_TOLERANCES: tuple[tuple[str, Tolerance], ...] = (
    # counts of ticks at a limit: a sample that lies at the threshold may tip either way
    ("faults.limit.*.ticks", Tolerance(abs=2.0, rel=1e-3)),
    ("faults.limit.*.episodes", Tolerance(abs=1.0)),
    # counts and classes
    ("faults.detections", Tolerance(exact=True)),
    ("perception.decisions", Tolerance(exact=True)),
    ("perception.lifts", Tolerance(exact=True)),
    ("*predicted_class", Tolerance(exact=True)),
    # event times (a detection, a decision, a lift's onset): two ticks of the 1 kHz loop
    ("*_s", Tolerance(abs=2e-3)),
    ("faults.first.time_s", Tolerance(abs=2e-3)),
    # processed EMG (fraction of MVC) and activations
    ("metrics.emg.*", Tolerance(abs=1e-6, rel=REL)),
    # time-series statistics: relative to the series' peak magnitude (see scale_for)
    ("ts.*", Tolerance(abs=1e-9, rel=REL)),
    # moments, torques, forces, angles and the rest
    ("*", Tolerance(abs=1e-9, rel=REL)),
)


def parse_tolerances(raw, where: str) -> tuple[tuple[str, Tolerance], ...]:
    """A reference file's ``tolerances``: ``{"pattern": {"abs": a, "rel": r}}`` or
    ``{"pattern": "exact"}``, checked (one line naming the pattern and the fix)."""
    from exolift.validate import number

    if raw is None:
        return ()
    if not isinstance(raw, Mapping):
        raise RegressInputError(
            f"{where}: tolerances must be an object of pattern -> {{abs, rel}}, got "
            f'{type(raw).__name__}; e.g. "tolerances": {{"ts.*": {{"rel": 1e-3}}}}'
        )
    out = []
    for pat, tol in raw.items():
        if tol == "exact":
            out.append((str(pat), Tolerance(exact=True)))
            continue
        if not isinstance(tol, Mapping) or not set(tol) <= {"abs", "rel"} or not tol:
            raise RegressInputError(
                f'{where}: tolerances[{pat!r}] = {tol!r} must be {{"abs": a, "rel": r}} '
                '(either or both) or "exact"'
            )
        kw = {
            k: number(f"{where}: tolerances[{pat!r}].{k}", v, ge=0.0, error=RegressInputError)
            for k, v in tol.items()
        }
        out.append((str(pat), Tolerance(**kw)))
    return tuple(out)


def tolerance(
    trial: str, key: str, rules: Sequence[tuple[str, Tolerance]] = DEFAULT_TOLERANCES
) -> Tolerance:
    """The tolerance of ``key`` in ``trial``: the first rule whose pattern matches."""
    long = f"{trial}/{key}"
    for pat, tol in rules:
        if fnmatch.fnmatchcase(long, pat) or ("/" not in pat and fnmatch.fnmatchcase(key, pat)):
            return tol
    return Tolerance(abs=1e-9, rel=REL)


#: Groups whose members share one scale, their largest magnitude: the static optimisation's
#: reserve torques per joint, whose small components are set by the solver's convergence, not
#: by their own size (on other numpy/OpenBLAS kernels they moved up to 2e-5 of their value
#: while the largest, l5s1_flexion, moved 5e-11: docs/regress.md).
GROUP_SCALES = ("metrics.reserves_rms_nm.",)


def scale_for(key: str, ref: float, values: Mapping) -> float:
    """What ``rel`` multiplies: ``|ref|``, and for ``ts.<col>.<stat>`` at least the series'
    reference peak magnitude (``max(|min|, |max|)``): a mean or a quantile near zero of a
    30 Nm trace is as uncertain as the trace, not as its own small size."""
    scale = abs(ref)
    for prefix in GROUP_SCALES:
        if key.startswith(prefix):
            for k, v in values.items():
                if k.startswith(prefix) and _is_num(v) and math.isfinite(v):
                    scale = max(scale, abs(v))
    if key.startswith("ts."):
        col = key[3:].rsplit(".", 1)[0]
        for stat in ("min", "max"):
            v = values.get(f"ts.{col}.{stat}")
            if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
                scale = max(scale, abs(v))
    return scale


# ---------------------------------------------------------------------------------------------
# Comparison

OK, MOVED, MISSING, NEW, FAILED = "ok", "REGRESSED", "MISSING", "new", "FAILED"


@dataclass(frozen=True)
class Row:
    """One compared value."""

    trial: str
    key: str
    ref: object
    now: object
    delta: float | None
    bound: float | None
    tol: str
    status: str

    @property
    def bad(self) -> bool:
        return self.status in (MOVED, MISSING, FAILED)

    @property
    def ratio(self) -> float:
        """|delta| / bound (how far beyond its tolerance; inf for a change of an exact value)."""
        if self.status in (MISSING, FAILED):
            return math.inf
        if self.delta is None:
            return 0.0 if self.status == OK else math.inf
        if not self.bound:
            return 0.0 if self.delta == 0 else math.inf
        return abs(self.delta) / self.bound


def _is_num(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def compare_value(
    trial: str, key: str, ref, now, rules, ref_values: Mapping, noise: Mapping | None = None
) -> Row:
    """One value against its reference (see :func:`tolerance`, :func:`scale_for`); ``noise``:
    the reference's measured noise floor (:func:`noise_floor`), which widens the bound to
    :func:`noise_bound` where that is larger."""
    tol = tolerance(trial, key, rules)
    if _is_num(ref) and _is_num(now) and not tol.exact:
        r, n = float(ref), float(now)
        bound, floor = _bounds(tol, key, r, ref_values, noise)
        text = tol.text()
        if floor > bound:
            bound = floor
            text = f"{NOISE_FACTOR:g}x noise"
        delta = n - r
        ok = abs(delta) <= bound
        return Row(trial, key, ref, now, delta, bound, text, OK if ok else MOVED)
    if _is_num(ref) and _is_num(now):
        same = float(ref) == float(now)
        delta = float(now) - float(ref)
    else:  # strings, booleans, None: equal and of the same kind
        same = type(ref) is type(now) and ref == now
        delta = None
    return Row(trial, key, ref, now, delta, None, "exact", OK if same else MOVED)


def compare(
    reference: Mapping[str, Mapping],
    now: Mapping[str, Mapping],
    rules: Sequence[tuple[str, Tolerance]] = DEFAULT_TOLERANCES,
    failures: Mapping[str, str] | None = None,
    noise: Mapping | None = None,
) -> list[Row]:
    """Every value of ``reference`` (trial -> key -> value) against ``now``: a row each;
    keys only in ``now`` are ``new`` (not a regression), a failed trial is one ``FAILED`` row.
    ``noise``: the reference's measured noise floor (:func:`noise_floor`)."""
    failures = failures or {}
    rows: list[Row] = []
    for trial, ref_vals in reference.items():
        if trial in failures:
            rows.append(Row(trial, "(trial)", "ran", failures[trial], None, None, "-", FAILED))
            continue
        now_vals = now.get(trial)
        if now_vals is None:
            rows.append(Row(trial, "(trial)", "ran", "not run", None, None, "-", MISSING))
            continue
        for key, ref in ref_vals.items():
            if key not in now_vals:
                rows.append(Row(trial, key, ref, None, None, None, "-", MISSING))
            else:
                rows.append(compare_value(trial, key, ref, now_vals[key], rules, ref_vals, noise))
        for key in sorted(now_vals.keys() - ref_vals.keys()):
            rows.append(Row(trial, key, None, now_vals[key], None, None, "-", NEW))
    return rows


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def format_table(rows: Sequence[Row], *, verbose: bool = False, limit: int | None = None) -> str:
    """The rows that regressed (all rows with ``verbose``), worst first, as a text table:
    metric, reference, now, delta, tolerance, status."""
    shown_rows = [r for r in rows if verbose or r.bad or r.status == NEW]
    shown_rows.sort(key=lambda r: (not r.bad, -min(r.ratio, 1e300), r.trial, r.key))
    if limit is not None and len(shown_rows) > limit:
        cut = len(shown_rows) - limit
        shown_rows = shown_rows[:limit]
    else:
        cut = 0
    head = ("metric", "reference", "now", "delta", "tolerance", "status")
    body = []
    for r in shown_rows:
        delta = "-" if r.delta is None else f"{r.delta:+.3g}"
        tol = r.tol if r.bound is None else f"{r.bound:.3g} ({r.tol})"
        status = r.status if r.status != MOVED else f"{r.status} ({_times(r.ratio)})"
        body.append((f"{r.trial}/{r.key}", _fmt(r.ref), _fmt(r.now), delta, tol, status))
    widths = [
        max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(head)
    ]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True)).rstrip()]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(b, widths, strict=True)).rstrip() for b in body]
    if cut:
        lines.append(f"... and {cut} more (see --verbose)")
    return "\n".join(lines)


def _times(ratio: float) -> str:
    return "changed" if math.isinf(ratio) else f"{ratio:.3g}x tol"


# ---------------------------------------------------------------------------------------------
# Running the set


def _one_thread():
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a dependency of scikit-learn
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(1)


def run_one(trial: dict, opts, spec_settings: dict, nudge_m: float = 0.0) -> dict:
    """Run one trial (in a worker) and return its values or its one-line error; ``nudge_m``:
    the pelvis raised by that much at the first step (:class:`Nudge`; 0: not at all).

    Returns ``{"name", "values", "controller", "wall_s", "error"}``; never raises for a
    failed trial (a trial that fails is a regression, reported as such).
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    t0 = time.perf_counter()
    t = RegressTrial.from_dict(trial)
    try:
        from exolift.experiments.trial.run import run_trial

        spec, topts = trial_inputs(t, opts, spec_settings)
        observers = (Nudge(nudge_m),) if nudge_m else ()
        with _one_thread():
            run = run_trial(spec, topts, observers=observers)
        fault = topts.faults[0] if t.fault is not None else None
        values = trial_values(run, fault)
        from exolift.experiments.trial.outputs import _jsonable

        return {
            "name": t.name,
            "values": values,
            "controller": _jsonable(run["summary"].get("controller", {})),
            "wall_s": time.perf_counter() - t0,
            "error": None,
        }
    except Exception as exc:  # noqa: BLE001 - a failed trial is a finding, not a crash
        from exolift.experiments.campaign.state import one_line

        return {
            "name": t.name,
            "values": None,
            "controller": None,
            "wall_s": time.perf_counter() - t0,
            "error": one_line(exc),
        }


@dataclass
class SetResult:
    """The values of a run of the set (trial -> key -> value), its failures and timing."""

    values: dict = field(default_factory=dict)
    controller: dict = field(default_factory=dict)
    failures: dict = field(default_factory=dict)
    wall_s: float = 0.0
    trial_wall_s: dict = field(default_factory=dict)


def run_set(
    trials: Sequence[RegressTrial],
    opts=None,
    spec_settings: Mapping | None = None,
    *,
    workers: int = DEFAULT_WORKERS,
    progress=None,
    nudge_m: float = 0.0,
) -> SetResult:
    """Run ``trials`` with ``opts`` (:class:`TrialOptions`, default the paper's controller)
    on ``workers`` spawned processes (at most one per trial; 1: in this process);
    ``progress(fraction)``; ``nudge_m``: see :func:`run_one`."""
    import concurrent.futures as cf

    from exolift.experiments.campaign.backends import InProcessBackend, LocalBackend
    from exolift.experiments.trial.options import TrialOptions

    opts = opts or TrialOptions()
    if opts.faults:
        raise RegressInputError(
            "regress runs its own fault trials; remove the [[faults]] tables from --config"
        )
    settings = dict(spec_settings or {})
    for t in trials:  # every trial's settings are checked before any runs
        trial_inputs(t, opts, settings)
    t0 = time.perf_counter()
    n = max(1, min(int(workers), len(trials)))
    res = SetResult()
    backend = InProcessBackend() if int(workers) == 1 else LocalBackend(n)
    done = 0
    with backend:
        # the longest trials first, so that the workers finish together
        order = sorted(trials, key=lambda t: (t.protocol != "validation", t.name))
        futs = [backend.submit(run_one, t.as_dict(), opts, settings, nudge_m) for t in order]
        for fut in cf.as_completed(futs):
            out = fut.result()
            done += 1
            if progress is not None:
                progress(done / len(futs))
            res.trial_wall_s[out["name"]] = out["wall_s"]
            if out["error"] is not None:
                res.failures[out["name"]] = out["error"]
            else:
                res.values[out["name"]] = out["values"]
                res.controller[out["name"]] = out["controller"]
    names = [t.name for t in trials]
    res.values = {k: res.values[k] for k in names if k in res.values}
    res.controller = {k: res.controller[k] for k in names if k in res.controller}
    res.wall_s = time.perf_counter() - t0
    return res


# ---------------------------------------------------------------------------------------------
# The reference file


def controller_record(opts, *, controller: str | None, config: Path | None) -> dict:
    """The controller under test as the reference stores it: its spec, its keyword arguments,
    the law gains, the ablations and the ``--config`` file (path and SHA-256)."""
    rec = {
        "spec": controller or "paper",
        "kwargs": dict(getattr(opts, "controller_kwargs", None) or {}),
        "law": opts.law.as_dict(),
        "ablations": list(opts.ablations),
        "config": None,
    }
    if config is not None:
        data = Path(config).read_bytes()
        rec["config"] = {"path": str(config), "sha256": hashlib.sha256(data).hexdigest()}
    return rec


def make_reference(
    trial_set: str,
    trials: Sequence[RegressTrial],
    result: SetResult,
    controller: dict,
    *,
    reason: str,
    tolerances: Mapping | None = None,
    noise: Mapping | None = None,
) -> dict:
    """The reference file's content (see docs/regress.md); ``noise``: the measured noise
    floor (:func:`noise_floor`), ``None`` when it was not measured."""
    from exolift import __version__
    from exolift.provenance import provenance

    first = next(iter(result.controller.values()), {})
    return {
        "written_by": WRITER,
        "schema_version": SCHEMA_VERSION,
        "exolift_version": __version__,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "reason": reason,
        "trial_set": {"name": trial_set, "trials": [t.as_dict() for t in trials]},
        "controller": {**controller, "parameters": first},
        "tolerances": dict(tolerances or {}),
        "versions": provenance(),
        "noise": None
        if noise is None
        else {"nudges_m": list(NUDGES_M), "factor": NOISE_FACTOR, **noise},
        "values": result.values,
    }


def read_reference(path: str | Path) -> dict:
    """A reference file exolift wrote, checked; a one-line :class:`RegressError` otherwise."""
    path = Path(path)
    if not path.exists():
        raise RegressError(
            f"reference {path} does not exist; record one with: exolift regress --update "
            f'--reason "first reference" --reference {path}'
        )
    if path.is_dir():
        raise RegressError(f"reference {path} is a folder; pass the reference JSON file")
    try:
        ref = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise RegressError(
            f"reference {path} is not readable JSON ({exc}); pass a file "
            "that exolift regress --update wrote"
        ) from None
    if not isinstance(ref, dict) or ref.get("written_by") != WRITER:
        raise RegressError(
            f'reference {path} was not written by exolift regress (no "written_by": '
            f'"{WRITER}"); pass one it wrote, or record one with --update --reference NEW'
        )
    sv = ref.get("schema_version")
    if not isinstance(sv, int) or sv > SCHEMA_VERSION:
        raise RegressError(
            f"reference {path} has schema_version {sv!r}, this exolift reads up to "
            f"{SCHEMA_VERSION}; upgrade exolift or record it again with --update"
        )
    for key in ("trial_set", "values"):
        if not isinstance(ref.get(key), dict):
            raise RegressError(f"reference {path} lacks {key!r}; record it again with --update")
    trials = ref["trial_set"].get("trials")
    if not isinstance(trials, list):
        raise RegressError(f"reference {path}: trial_set.trials is not a list; record it again")
    ref["trial_set"]["trials"] = [RegressTrial.from_dict(t) for t in trials]
    ref["_rules"] = parse_tolerances(ref.get("tolerances"), str(path))
    noise = ref.get("noise")
    valid = isinstance(noise, dict) and all(
        isinstance(noise.get(k), dict) and all(_is_num(v) for v in noise[k].values())
        for k in ("relative", "absolute")
    )
    if noise is not None and not valid:
        raise RegressError(
            f"reference {path}: noise lacks its relative and absolute floors (numbers by "
            "key); record it again with --update"
        )
    ref["_noise"] = noise
    return ref


def check_reference_writable(path: str | Path) -> Path:
    """Refuse, before any trial runs, to write a reference over a file exolift regress did
    not write (a new file, or one carrying ``"written_by": WRITER``, may be written)."""
    from exolift.io import OutputError, _writable_parent

    path = Path(path)
    if path.is_dir():
        raise OutputError(f"--reference {path} is a folder; pass a file name")
    if path.is_symlink():
        raise OutputError(f"--reference {path} is a symbolic link; pass the file itself")
    if path.exists():
        try:
            ours = json.loads(path.read_text()).get("written_by") == WRITER
        except (OSError, UnicodeDecodeError, ValueError, AttributeError):
            ours = False
        if not ours:
            raise OutputError(
                f"--reference {path} exists and was not written by exolift regress; "
                "choose a new file (exolift replaces only a reference it wrote)"
            )
    _writable_parent(path, path.resolve(), "--reference")
    return path


def write_reference(path: str | Path, ref: Mapping) -> Path:
    """Write ``ref`` to ``path`` atomically (after :func:`check_reference_writable`)."""
    from exolift.experiments.trial.outputs import _jsonable
    from exolift.io import write_text_atomic

    check_reference_writable(path)
    body = {k: v for k, v in ref.items() if not k.startswith("_")}
    text = json.dumps(_jsonable(body), indent=1, sort_keys=False, allow_nan=False) + "\n"
    return write_text_atomic(path, text)


def check_same_set(ref: Mapping, trials: Sequence[RegressTrial], path: Path) -> None:
    """The reference's trial set must be the one run (else its numbers mean other trials)."""
    stored = list(ref["trial_set"]["trials"])
    if stored != list(trials):
        name = ref["trial_set"].get("name")
        raise RegressError(
            f"reference {path} holds the {name!r} trial set, which differs from the one asked "
            f"for ({len(stored)} vs {len(trials)} trials); pass the same set (--quick or not) "
            "or record the reference again with --update"
        )


def parameter_changes(ref_params: Mapping, now_params: Mapping) -> list[str]:
    """The controller parameters (numbers, names) that differ between two ``controller``
    records, as ``key: ref -> now`` lines (information: the metrics decide)."""
    a: dict = {}
    b: dict = {}
    _flatten("controller", ref_params or {}, a)
    _flatten("controller", now_params or {}, b)
    out = []
    for k in sorted(a.keys() | b.keys()):
        if a.get(k) != b.get(k):
            out.append(f"{k}: {_fmt(a.get(k))} -> {_fmt(b.get(k))}")
    return out
