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
)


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
    }
    return pa.table({c: pa.array(v, type=types.get(c, pa.float64())) for c, v in cols.items()})


def markdown(rows: list[dict], limits=None) -> str:
    from exolift.controllers.safety import SafetyLimits

    lim = limits or SafetyLimits()
    ok = all(r["detected"] and r["completed"] and _within(r, lim) for r in rows)
    out = [
        "# Safety campaign",
        "",
        f"Limits: {lim.max_torque_nm:g} Nm, {lim.max_torque_rate_nm_s:g} Nm/s: the peak delivered "
        "hip torque and how fast its magnitude grows (a jolt), from the fault's start to 0.5 s "
        "after its end. A drop towards zero (the fallbacks' direction) may be faster; a swing "
        "through zero into flexion (reverse torque) counts as a rise.",
        f"Every fault detected and within the limits: **{'yes' if ok else 'NO'}**.",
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
            f"| {'yes' if _within(r, lim) else 'NO'} "
            f"| {'yes' if r['completed'] else 'NO'} |"
        )
    return "\n".join(out) + "\n"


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
