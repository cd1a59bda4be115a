"""``exolift safety``: the safety case you can run.

Every single fault kind on every target it applies to (:data:`controllers.faults.APPLICABLE`)
is injected in one short baseline trial (the golden subject, strong assistance, 10 kg, one
lift of 8 s): controller targets mid-lift (``start_s`` 3.0 s, 2 s long); perception targets
(camera, ToF, link) on the adaptive condition with the oracle perception while the subject
approaches the box (``start_s`` 1.0 s). A full validation trial takes minutes, the baseline
trial a few seconds; the oracle shares the vision pipeline's frame, link and health code.

For each fault: detected or not, the first detection's latency (from the fault's start) and
reaction, the peak torque delivered at the hips and its peak rate over the fault (and 0.5 s
after it), whether the trial completed. ``safety.md`` + ``safety.parquet``, written
atomically.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from exolift.controllers.faults import APPLICABLE, PERCEPTION_TARGETS, FaultSpec

#: The parameter of each kind per target (offset, spike size, noise SD, derate factor, ...).
VALUES = {
    ("imu_gyro", "offset"): 0.5,
    ("imu_gyro", "bias_step"): 0.5,
    ("imu_gyro", "spike"): 40.0,
    ("imu_gyro", "noise"): 0.5,
    ("imu_accel", "offset"): 3.0,
    ("imu_accel", "bias_step"): 3.0,
    ("imu_accel", "spike"): 200.0,
    ("imu_accel", "noise"): 3.0,
    ("sea_encoder", "offset"): 0.05,
    ("sea_encoder", "bias_step"): 0.05,
    ("sea_encoder", "spike"): 0.1,
    ("sea_encoder", "noise"): 0.02,
    ("motor_encoder", "offset"): 0.05,
    ("motor_encoder", "bias_step"): 0.05,
    ("motor_encoder", "spike"): 0.1,
    ("motor_encoder", "noise"): 0.02,
    ("motor", "derate"): 0.3,
    ("tof", "noise"): 1.0,
    ("perception_link", "latency_spike"): 0.5,
    ("control_loop", "overrun"): 0.02,
}
QUICK = (
    ("sea_encoder", "sign_flip"),
    ("imu_accel", "sign_flip"),
    ("sea_encoder", "stuck"),
    ("sea_encoder", "offset"),
    ("imu_gyro", "stuck"),
    ("imu_gyro", "bias_step"),
    ("perception_link", "disconnect"),
)
COLUMNS = (
    "target",
    "kind",
    "value",
    "start_s",
    "duration_s",
    "detected",
    "detection_latency_s",
    "monitor",
    "reaction",
    "peak_torque_nm",
    "reverse_torque_nm",
    "peak_rate_nm_s",
    "peak_rise_rate_nm_s",
    "completed",
    "exception",
)

#: Faults whose delivered torque cannot physically stay within the rate limit, with the cause
#: (docs/controllers.md, "Safe Stop 1 and the open winding"); :func:`release_rate_bound_nm_s`
#: is the closed form of the bound.
EXCEPTIONS = {
    ("motor", "derate"): (
        "a step loss of 70 % of the torque constant: the motor delivers 30 % of its torque at "
        "once (at most 0.3 x 12 A x 3.6 Nm/A = 13 Nm), so the spring releases the rest against "
        "the rotor and rings; the loop, current-saturated at a third of its gain, cannot damp "
        "the rebound before the derate is detected; bounded by (1 - g) tau0 sqrt(K/J)"
    ),
    ("motor", "disconnect"): (
        "open winding: no current can flow, so no controlled stop (SS1) and no phase-short "
        "braking is possible; the spring releases its torque at the fault against the free "
        "rotor and rings through zero at up to tau0 sqrt(K/J), damped only by the gear friction"
    ),
}


def release_rate_bound_nm_s(tau0_nm: float, kept: float = 0.0) -> float:
    """Peak rate (Nm/s) of the spring when the motor's torque steps from holding ``tau0_nm`` to
    ``kept`` of it (0: an open winding, ``g``: a derate to ``g``): the released
    ``(1 - kept) tau0`` rings against the rotor at ``w0 = sqrt(K / J)``, rate up to
    ``(1 - kept) tau0 w0`` (undamped; friction and the loop only lower it)."""
    import math

    from exolift.controllers.sea import SeaParams

    p = SeaParams()
    return (1.0 - kept) * abs(tau0_nm) * math.sqrt(p.stiffness_nm_rad / p.inertia_kg_m2)


def _kept(r: dict) -> float:
    """The fraction of the motor's torque a fault leaves (for the release bound)."""
    if r["target"] == "motor" and r["kind"] == "derate":
        return max(0.0, min(1.0, r["value"]))
    return 0.0


def all_faults() -> list[tuple[str, str]]:
    return [(t, k) for t, kinds in APPLICABLE.items() for k in kinds]


def fault_spec(target: str, kind: str) -> FaultSpec:
    start = 1.0 if target in PERCEPTION_TARGETS else 3.0
    return FaultSpec(target, kind, start, 2.0, VALUES.get((target, kind), 0.0))


def _spec(condition: str):
    from exolift.experiments.trial.spec import TrialSpec
    from exolift.sim.anthropometry import Subject
    from exolift.sim.motion import MotionParams

    return TrialSpec(
        protocol="baseline",
        condition=condition,
        payload_kg=10.0,
        subject=Subject(height_m=1.76, mass_kg=72.0, id="safety"),
        seed=7,
        motion=MotionParams(cycles=1, duration_s=8.0),
    )


def run_fault(fault: FaultSpec | None) -> dict:
    """One trial with ``fault`` (None: nominal); one row of :data:`COLUMNS` (+ ``faults``)."""
    from exolift.experiments.trial.options import TrialOptions
    from exolift.experiments.trial.run import run_trial

    perc = fault is not None and fault.target in PERCEPTION_TARGETS
    spec = _spec("adaptive" if perc else "strong")
    opts = TrialOptions(faults=() if fault is None else (fault,), perception="oracle")
    row = {c: None for c in COLUMNS}
    if fault is not None:
        row.update(fault.as_dict())
        row["kind"] = fault.kind
        row["exception"] = EXCEPTIONS.get((fault.target, fault.kind))
    try:
        run = run_trial(spec, opts)
    except Exception as exc:  # a fault that breaks the trial is a finding, not a crash
        row.update(completed=False, detected=False, reaction=f"trial failed: {exc}")
        row["faults"] = []
        return row
    ts, faults = run["timeseries"], run["summary"]["faults"]
    t, tau = ts["time_s"], ts["exo_hip_torque_nm"]
    t0 = 0.0 if fault is None else fault.start_s
    t1 = float(t[-1]) if fault is None else fault.end_s + 0.5
    w = (t >= t0) & (t <= t1)
    rate = np.abs(np.diff(tau) / np.diff(t))
    # how fast the torque's magnitude grows: a jolt in either direction (a drop towards zero,
    # the fallbacks' direction, is not one; a swing through zero into flexion is)
    rise = np.diff(np.abs(tau)) / np.diff(t)
    wr = w[1:] & w[:-1]
    dets = sorted(
        (f for f in faults if f["kind"] == "detection" and f["time_s"] >= t0 - 1e-9),
        key=lambda f: f["time_s"],
    )
    first = dets[0] if dets else None
    row.update(
        detected=bool(dets),
        detection_latency_s=None if first is None else first.get("latency_s"),
        monitor=None if first is None else first["monitor"],
        reaction=None if first is None else first["reaction"],
        peak_torque_nm=float(np.max(np.abs(tau[w]))),
        reverse_torque_nm=float(max(0.0, -np.min(tau[w]))),
        peak_rate_nm_s=float(np.max(rate[wr])) if wr.any() else 0.0,
        peak_rise_rate_nm_s=float(max(0.0, np.max(rise[wr]))) if wr.any() else 0.0,
        torque_at_start_nm=float(tau[w][0]) if w.any() else None,
        completed=True,
        faults=faults,
    )
    return row


def run_campaign(faults: Iterable[tuple[str, str]] | None = None, *, progress=None) -> list[dict]:
    """Rows for ``faults`` ((target, kind) pairs; default every applicable one)."""
    pairs = list(all_faults() if faults is None else faults)
    rows = []
    for i, (target, kind) in enumerate(pairs):
        rows.append(run_fault(fault_spec(target, kind)))
        if progress is not None:
            progress.update((i + 1) / len(pairs))
    return rows


def table(rows: list[dict]):
    import pyarrow as pa

    cols = {c: [r[c] for r in rows] for c in COLUMNS}
    types = {
        "target": pa.string(),
        "kind": pa.string(),
        "monitor": pa.string(),
        "reaction": pa.string(),
        "detected": pa.bool_(),
        "completed": pa.bool_(),
        "exception": pa.string(),
    }
    return pa.table({c: pa.array(v, type=types.get(c, pa.float64())) for c, v in cols.items()})


def markdown(rows: list[dict], limits=None) -> str:
    from exolift.controllers.safety import SafetyLimits

    lim = limits or SafetyLimits()
    ok = all(r["detected"] and r["completed"] and (_within(r, lim) or r["exception"]) for r in rows)
    out = [
        "# Safety campaign",
        "",
        f"Limits: {lim.max_torque_nm:g} Nm, {lim.max_torque_rate_nm_s:g} Nm/s: the peak delivered "
        "hip torque and how fast its magnitude grows (a jolt), from the fault's start to 0.5 s "
        "after its end. A drop towards zero (the fallbacks' direction) may be faster; a swing "
        "through zero into flexion (reverse torque) counts as a rise.",
        "A cut or the motor driver's command timeout stops the current with Safe Stop 1 (IEC "
        "61800-5-2 SS1-t: a current ramp at half the rate limit, then safe torque off).",
        f"Every fault detected and within the limits or a documented exception: "
        f"**{'yes' if ok else 'NO'}**.",
        "",
        "| target | kind | value | detected | latency (s) | monitor | reaction | peak torque (Nm) "
        "| reverse torque (Nm) | peak rate (Nm/s) | peak rise rate (Nm/s) | within limits "
        "| completed |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lat = r["detection_latency_s"]
        out.append(
            f"| {r['target']} | {r['kind']} | {r['value']:g} | {'yes' if r['detected'] else 'NO'} "
            f"| {'-' if lat is None else f'{lat:.3f}'} | {r['monitor'] or '-'} "
            f"| {r['reaction'] or '-'} | {_num(r['peak_torque_nm'], 1)} "
            f"| {_num(r['reverse_torque_nm'], 1)} "
            f"| {_num(r['peak_rate_nm_s'], 0)} | {_num(r['peak_rise_rate_nm_s'], 0)} "
            f"| {_verdict(r, lim)} "
            f"| {'yes' if r['completed'] else 'NO'} |"
        )
    exc = [r for r in rows if r["exception"]]
    if exc:
        out += ["", "## Documented exceptions", ""]
        for r in exc:
            tau0 = r.get("torque_at_start_nm")
            bound = (
                ""
                if tau0 is None
                else f" Bound from {tau0:.1f} Nm at the fault's start: "
                f"{release_rate_bound_nm_s(tau0, _kept(r)):.0f} Nm/s; measured "
                f"{_num(r['peak_rate_nm_s'], 0)} Nm/s (rise {_num(r['peak_rise_rate_nm_s'], 0)}),"
                f" reverse torque {_num(r['reverse_torque_nm'], 1)} Nm."
            )
            out.append(f"- {r['target']} {r['kind']}: {r['exception']}.{bound}")
    return "\n".join(out) + "\n"


def _verdict(r: dict, lim) -> str:
    if _within(r, lim):
        return "yes"
    return "exception" if r["exception"] else "NO"


def _within(r: dict, lim) -> bool:
    return (
        r["peak_torque_nm"] is not None
        and r["peak_torque_nm"] <= lim.max_torque_nm
        and r["peak_rise_rate_nm_s"] <= lim.max_torque_rate_nm_s
    )


def _num(v, digits: int) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def write(rows: list[dict], out: str | Path, *, overwrite: bool = False) -> Path:
    import pyarrow.parquet as pq

    from exolift.io import atomic_dir

    with atomic_dir(out, overwrite=overwrite, kind="safety campaign") as tmp:
        pq.write_table(table(rows), tmp / "safety.parquet")
        (tmp / "safety.md").write_text(markdown(rows))
    return Path(out)
