"""``exolift campaign``: many trials of a virtual cohort, in parallel, resumable; and the
campaign's tables (``results.parquet``, ``decisions.parquet``) for the analysis.

A campaign folder (docs/campaigns.md):

* ``campaign.json``: the design (protocol, design, subjects, seeds, perception, motion
  settings), and each trial's subject, condition, payload, seed and status
  (``pending`` / ``running`` / ``done`` / ``failed`` with its one-line error); rewritten
  atomically after every change.
* ``trials/<trial_id>/``: one trial folder each (``summary.json``, ``timeseries.parquet``),
  written atomically by :func:`experiments.run_trial.write_trial`.
* ``results.parquet`` (+ ``decisions.parquet`` for the validation), then the analysis
  (``optimization.json`` / ``stats.json``, ``report.md``, ``figures/``).

Trial ids and seeds depend only on (campaign seed, subject, condition, payload), never on the
order trials run in or on the number of workers, so a resumed or re-run campaign with the same
design gives the same trials. Where the trials run is a :mod:`experiments.backends` backend.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import re
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from exolift.errors import ExoliftError
from exolift.experiments.backends import Backend

FORMAT = 1
PROTOCOLS = ("baseline", "validation")
DESIGNS = ("full", "fractional")
PAYLOADS_KG = (5.0, 10.0, 15.0)
LEVELS = ("low", "medium", "strong")
VALIDATION_CONDITIONS = ("no_exo", "static", "adaptive")
#: Fixed order of the conditions in the seed derivation (never reorder: it changes seeds).
_SEED_CONDITIONS = ("no_exo", "low", "medium", "strong", "static", "adaptive")
#: The paper's fractional-factorial baseline design: the corners (low/strong x 5/15 kg), the
#: midpoint (medium, 10 kg) and the three no-exoskeleton baselines: 8 of the 12 conditions.
FRACTIONAL_CONDITIONS: tuple[tuple[str, float], ...] = (
    ("no_exo", 5.0),
    ("no_exo", 10.0),
    ("no_exo", 15.0),
    ("low", 5.0),
    ("low", 15.0),
    ("strong", 5.0),
    ("strong", 15.0),
    ("medium", 10.0),
)
#: Normalised assistance A in [-1, 1] over the subject's [low, strong] (docs/analysis.md).
ASSISTANCE = {"low": -1.0, "medium": 0.0, "strong": 1.0, "static": -1.0}
CLASS_NAMES = ("light", "medium", "heavy")
DEFAULT_SUBJECTS = 12
STATUSES = ("pending", "running", "done", "failed")


class CampaignError(ExoliftError):
    """Bad campaign input or a folder that cannot be used (one line, shown by the CLI)."""


# ---------------------------------------------------------------------------- the design


@dataclass(frozen=True)
class CampaignDesign:
    """What a campaign runs; stored in ``campaign.json`` and compared on ``--resume``."""

    protocol: str = "baseline"
    design: str = "full"
    subjects: int = DEFAULT_SUBJECTS
    seed: int = 0
    cohort_seed: int = 0
    perception: str = "oracle"
    duration_s: float | None = None  # baseline acquisition (None: MotionParams default, 30 s)
    cycles: int | None = None  # baseline lifting cycles (None: 7)
    rounds: int | None = None  # validation rounds (None: 3)
    held_out_boxes: bool = False  # validation boxes of the held-out types and layouts

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise CampaignError(f"unknown protocol {self.protocol!r}; use baseline or validation")
        if self.design not in DESIGNS:
            raise CampaignError(f"unknown design {self.design!r}; use full or fractional")
        if self.design == "fractional" and self.protocol != "baseline":
            raise CampaignError("--design fractional applies to the baseline protocol only")
        if not isinstance(self.subjects, int) or self.subjects < 1:
            raise CampaignError(f"--subjects must be at least 1, got {self.subjects}")
        from exolift.experiments.run_trial import PERCEPTION_MODES

        if self.perception not in PERCEPTION_MODES:
            raise CampaignError(
                f"unknown perception {self.perception!r}; use {', '.join(PERCEPTION_MODES)}"
            )
        if self.duration_s is not None and not (
            math.isfinite(self.duration_s) and self.duration_s > 0
        ):
            raise CampaignError(f"--duration-s must be a positive number, got {self.duration_s}")
        if self.cycles is not None and self.cycles < 1:
            raise CampaignError(f"--cycles must be at least 1, got {self.cycles}")
        if self.rounds is not None and self.rounds < 1:
            raise CampaignError(f"--rounds must be at least 1, got {self.rounds}")

    def motion(self):
        """The trials' :class:`sim.motion.MotionParams`."""
        from exolift.sim.motion import MotionParams

        kw = {}
        if self.duration_s is not None:
            kw["duration_s"] = float(self.duration_s)
        if self.cycles is not None:
            kw["cycles"] = int(self.cycles)
        if self.rounds is not None:
            kw["rounds"] = int(self.rounds)
        return MotionParams(**kw)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> CampaignDesign:
        names = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass(frozen=True)
class TrialTask:
    """One trial of the plan."""

    trial_id: str
    subject: int
    subject_id: str
    condition: str
    payload_kg: float | None  # None for a validation trial (it lifts all three boxes)
    seed: int

    def to_dict(self) -> dict:
        return asdict(self)


def conditions(design: CampaignDesign) -> list[tuple[str, float | None]]:
    """(condition, payload) per subject, in a fixed order."""
    if design.protocol == "validation":
        return [(c, None) for c in VALIDATION_CONDITIONS]
    if design.design == "fractional":
        return list(FRACTIONAL_CONDITIONS)
    return [("no_exo", kg) for kg in PAYLOADS_KG] + [
        (lvl, kg) for lvl in LEVELS for kg in PAYLOADS_KG
    ]


def trial_id(protocol: str, subject: int, condition: str, payload_kg: float | None) -> str:
    """``baseline-s03-strong-15kg`` / ``validation-s03-adaptive``: the trial folder's name."""
    base = f"{protocol}-s{subject:02d}-{condition}"
    return base if payload_kg is None else f"{base}-{payload_kg:g}kg"


def trial_seed(
    campaign_seed: int, protocol: str, subject: int, condition: str, payload_kg: float | None
) -> int:
    """A 31-bit seed from (campaign seed, protocol, subject, condition, payload) only."""
    ss = np.random.SeedSequence(
        [
            int(campaign_seed),
            PROTOCOLS.index(protocol),
            int(subject),
            _SEED_CONDITIONS.index(condition),
            0 if payload_kg is None else int(round(payload_kg * 10)),
            0x5EED,
        ]
    )
    return int(ss.generate_state(1, dtype=np.uint32)[0] & 0x7FFFFFFF)


def plan(design: CampaignDesign) -> list[TrialTask]:
    """Every trial of the design, subject by subject."""
    tasks = []
    for n in range(design.subjects):
        for cond, kg in conditions(design):
            tasks.append(
                TrialTask(
                    trial_id=trial_id(design.protocol, n, cond, kg),
                    subject=n,
                    subject_id=f"s{n:02d}",
                    condition=cond,
                    payload_kg=kg,
                    seed=trial_seed(design.seed, design.protocol, n, cond, kg),
                )
            )
    return tasks


def preflight(design: CampaignDesign) -> None:
    """Check that the shortened motion fits (one line, before any worker starts)."""
    if design.protocol != "baseline":
        design.motion()
        return
    from exolift.experiments.cohort import virtual_subject
    from exolift.sim.boxes import load_catalogue
    from exolift.sim.motion import baseline_reference

    cat = load_catalogue()
    types, _ = cat.split(held_out=False)
    layout = cat.layout(cat.layouts_for(10.0, held_out=False)[0])
    baseline_reference(
        virtual_subject(0, cohort_seed=design.cohort_seed),
        box_type=cat.box_type(types[0]),
        box_mass_kg=layout.payload_kg,
        params=design.motion(),
        rng=np.random.default_rng([design.seed, 1]),
    )


# ---------------------------------------------------------------------------- one trial


def one_line(exc: BaseException) -> str:
    """An exception as one line: ``DivergenceError: t=12.9 s: tracking lost ...``."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def default_trial_fn(spec, opts):
    """The real trial (:func:`experiments.run_trial.run_trial`)."""
    from exolift.experiments.run_trial import run_trial

    return run_trial(spec, opts)


def task_spec(task: dict, design: dict):
    """The :class:`TrialSpec` and :class:`TrialOptions` of a planned trial."""
    from exolift.experiments.cohort import virtual_subject
    from exolift.experiments.run_trial import TrialOptions
    from exolift.experiments.trial import TrialSpec

    d = CampaignDesign.from_dict(design)
    motion = d.motion()
    opts = TrialOptions(perception=d.perception, motion=motion, held_out_boxes=d.held_out_boxes)
    spec = TrialSpec(
        protocol=d.protocol,
        condition=task["condition"],
        payload_kg=10.0 if task["payload_kg"] is None else float(task["payload_kg"]),
        subject=virtual_subject(task["subject"], cohort_seed=d.cohort_seed),
        seed=int(task["seed"]),
        motion=motion,
        physics_dt_s=opts.physics_dt_s,
        log_hz=opts.log_hz,
        held_out_boxes=d.held_out_boxes,
    )
    return spec, opts


def execute_trial(
    task: dict, design: dict, trials_dir: str | None, trial_fn: Callable | None = None
) -> dict:
    """Run one trial in a worker; never raises for a failed trial.

    ``trials_dir`` given: the worker writes ``trials_dir/<trial_id>/`` itself. ``None``: it
    returns the folder's files as ``{"files": {name: bytes}}`` for the driver to write (Ray).
    Returns ``{"trial_id", "status": "done" | "failed", "error", "wall_s", "files"}``.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    t0 = time.perf_counter()
    tid = task["trial_id"]
    try:
        from exolift.experiments.run_trial import write_trial

        spec, opts = task_spec(task, design)
        run = (trial_fn or default_trial_fn)(spec, opts)
        files = None
        if trials_dir is not None:
            write_trial(Path(trials_dir) / tid, run)
        else:
            with tempfile.TemporaryDirectory(prefix="exolift-trial-") as tmp:
                out = Path(tmp) / tid
                write_trial(out, run)
                files = {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()}
        return {
            "trial_id": tid,
            "status": "done",
            "error": None,
            "wall_s": time.perf_counter() - t0,
            "files": files,
        }
    except Exception as exc:  # noqa: BLE001 - a failed trial is a result, not a crash
        return {
            "trial_id": tid,
            "status": "failed",
            "error": one_line(exc),
            "wall_s": time.perf_counter() - t0,
            "files": None,
        }


def write_files_atomic(out: Path, files: dict[str, bytes]) -> None:
    """A trial folder from shipped files, atomically (the same layout a worker writes)."""
    from exolift.experiments.io import atomic_dir

    with atomic_dir(out) as tmp:
        for name, data in files.items():
            if "/" in name or name.startswith("."):
                raise CampaignError(f"refusing to write odd trial file name {name!r}")
            (tmp / name).write_bytes(data)


# ---------------------------------------------------------------------------- the folder


def write_json_atomic(path: Path, obj) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(obj, f, indent=2)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def trial_complete(folder: Path) -> bool:
    """A trial folder counts as done if its ``summary.json`` parses and has metrics."""
    p = folder / "summary.json"
    if not p.is_file():
        return False
    try:
        s = json.loads(p.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(s, dict) and isinstance(s.get("metrics"), dict)


def _clean_debris(trials: Path) -> list[str]:
    """Remove temporary folders an interrupted atomic write left behind."""
    removed = []
    if not trials.is_dir():
        return removed
    for p in trials.iterdir():
        if p.name.startswith(".") and re.search(r"\.(tmp|old)-", p.name):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p.name)
    return removed


@dataclass
class CampaignState:
    """``campaign.json``, kept in memory and rewritten atomically after every change."""

    path: Path
    design: CampaignDesign
    trials: dict[str, dict] = field(default_factory=dict)
    created: str = ""
    history: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        counts = {s: sum(t["status"] == s for t in self.trials.values()) for s in STATUSES}
        return {
            "format": FORMAT,
            "kind": "exolift campaign",
            "created": self.created,
            "updated": _now(),
            "design": self.design.to_dict(),
            "conditions": [{"condition": c, "payload_kg": kg} for c, kg in conditions(self.design)],
            "seeds": {
                "campaign": self.design.seed,
                "cohort": self.design.cohort_seed,
                "trials": "SeedSequence([campaign, protocol, subject, condition, payload*10, "
                "0x5EED]) -> 31 bits; see experiments.campaign.trial_seed",
            },
            "counts": counts,
            "history": self.history,
            "trials": self.trials,
        }

    def save(self) -> None:
        write_json_atomic(self.path, self.to_dict())

    def set(self, tid: str, **kw) -> None:
        self.trials[tid].update(kw)
        self.save()


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def _diff(a: dict, b: dict) -> str | None:
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            return f"{k} = {a.get(k)!r} there, {b.get(k)!r} now"
    return None


def load_campaign(out: Path) -> dict:
    p = out / "campaign.json"
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise CampaignError(f"{out} has no campaign.json; is it a campaign folder?") from None
    except ValueError as exc:
        raise CampaignError(
            f"{p} is not valid JSON ({exc}); remove it or use another --out"
        ) from exc


def open_campaign(out: Path, design: CampaignDesign, *, resume: bool) -> CampaignState:
    """The folder's state: new, or the existing one on ``--resume`` (same design only)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise CampaignError(f"--out {out} is a file; pass a folder")
    existing = out / "campaign.json"
    state = CampaignState(path=existing, design=design, created=_now())
    if existing.exists():
        if not resume:
            raise CampaignError(
                f"{out} already holds a campaign; "
                "pass --resume to finish it or choose another --out"
            )
        old = load_campaign(out)
        diff = _diff(old.get("design", {}), design.to_dict())
        if diff:
            raise CampaignError(
                f"cannot resume {out}: its campaign.json has a different design ({diff}); "
                "rerun with the same options or choose another --out"
            )
        state.created = old.get("created", state.created)
        state.history = list(old.get("history", []))
    elif out.exists() and any(p for p in out.iterdir() if p.name != "trials") and not resume:
        raise CampaignError(f"--out {out} exists and is not empty; choose a new or empty folder")
    (out / "trials").mkdir(parents=True, exist_ok=True)
    return state


@dataclass
class CampaignOutcome:
    out: Path
    total: int
    skipped: int
    done: int
    failed: int
    wall_s: float
    failures: dict[str, str]
    analysis_error: str | None = None
    written: list[Path] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.failed == 0 and self.analysis_error is None


def run_campaign(
    out: str | Path,
    design: CampaignDesign,
    backend: Backend,
    *,
    resume: bool = False,
    trial_fn: Callable | None = None,
    analyse: bool = True,
    progress: bool = True,
    stop_after: int | None = None,
) -> CampaignOutcome:
    """Run (or finish, with ``resume``) the campaign of ``design`` in ``out`` on ``backend``.

    Failed trials are recorded in ``campaign.json`` and do not stop the others. Afterwards
    ``results.parquet`` is built and, with ``analyse``, the analysis and report are written
    (an analysis error is reported in the outcome, the trial folders stay).
    ``stop_after``: stop submitting after that many trials finished (for tests of resume).
    """
    from exolift.experiments.progress import Progress

    out = Path(out)
    t0 = time.perf_counter()
    preflight(design)
    state = open_campaign(out, design, resume=resume)
    trials_dir = out / "trials"
    debris = _clean_debris(trials_dir)
    tasks = plan(design)
    todo: list[TrialTask] = []
    skipped = 0
    old_trials = load_campaign(out).get("trials", {}) if resume and state.path.exists() else {}
    for task in tasks:
        folder = trials_dir / task.trial_id
        prev = old_trials.get(task.trial_id, {})
        entry = {**task.to_dict(), "status": "pending", "error": None, "wall_s": None}
        if resume and trial_complete(folder):
            entry.update(status="done", wall_s=prev.get("wall_s"))
            skipped += 1
        else:
            if folder.exists():
                shutil.rmtree(folder)
            todo.append(task)
        state.trials[task.trial_id] = entry
    state.history.append(
        {
            "at": _now(),
            "action": "resume" if resume else "start",
            "backend": backend.name,
            "workers": backend.workers,
            "to_run": len(todo),
            "skipped_done": skipped,
            "removed_debris": debris,
        }
    )
    state.save()
    design_d = design.to_dict()
    dest = None if backend.ships_files else str(trials_dir)
    failures: dict[str, str] = {}
    n_done = 0
    finished = 0
    import concurrent.futures as cf

    in_flight: dict[cf.Future, TrialTask] = {}
    queue = list(todo)
    label = f"campaign {design.protocol} ({len(todo)} trials, {backend.workers} workers)"
    bar_cm = Progress(label, total=max(1, len(todo))) if progress else _NoProgress()
    try:
        with bar_cm as bar:
            while queue or in_flight:
                while (
                    queue
                    and len(in_flight) < backend.workers
                    and (stop_after is None or finished + len(in_flight) < stop_after)
                ):
                    task = queue.pop(0)
                    state.set(task.trial_id, status="running", started=_now())
                    try:
                        fut = backend.submit(
                            execute_trial, task.to_dict(), design_d, dest, trial_fn
                        )
                    except Exception as exc:  # noqa: BLE001 - e.g. a broken pool
                        fut = cf.Future()
                        fut.set_exception(exc)
                    in_flight[fut] = task
                if not in_flight:
                    break
                done, _ = cf.wait(list(in_flight), return_when=cf.FIRST_COMPLETED)
                for fut in done:
                    task = in_flight.pop(fut)
                    try:
                        res = fut.result()
                        if res["status"] == "done" and res.get("files") is not None:
                            write_files_atomic(trials_dir / task.trial_id, res["files"])
                    except Exception as exc:  # noqa: BLE001 - worker crash, ray error
                        res = {"status": "failed", "error": one_line(exc), "wall_s": None}
                    finished += 1
                    if res["status"] == "done":
                        n_done += 1
                        state.set(task.trial_id, status="done", error=None, wall_s=res["wall_s"])
                    else:
                        failures[task.trial_id] = res["error"]
                        state.set(
                            task.trial_id, status="failed", error=res["error"], wall_s=res["wall_s"]
                        )
                    bar.update(finished / max(1, len(todo)))
    except BaseException:
        for task in in_flight.values():
            if state.trials[task.trial_id]["status"] == "running":
                state.trials[task.trial_id]["status"] = "pending"
        state.save()
        raise
    outcome = CampaignOutcome(
        out=out,
        total=len(tasks),
        skipped=skipped,
        done=n_done,
        failed=len(failures),
        wall_s=time.perf_counter() - t0,
        failures=failures,
    )
    state.history[-1]["wall_s"] = round(outcome.wall_s, 3)
    state.save()
    if stop_after is not None and queue:
        return outcome
    if analyse:
        try:
            outcome.written = build_and_analyse(out)
        except ExoliftError as exc:
            outcome.analysis_error = str(exc)
    return outcome


class _NoProgress:
    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None

    def update(self, fraction: float) -> None:
        return None


# ---------------------------------------------------------------------------- the tables

#: The paper's muscles and their groups (results.parquet keeps these).
MUSCLE_GROUPS = {
    "esl_l": "back",
    "esl_r": "back",
    "esi_l": "back",
    "esi_r": "back",
    "bf_l": "leg",
    "bf_r": "leg",
    "rf_l": "leg",
    "rf_r": "leg",
}
#: Assumed lever arms (fraction of stature) and contact areas for the interaction estimates.
CUFF_LEVER_PER_HEIGHT = 0.125  # thigh cuff below the hip axis, ~0.22 m at 1.76 m
FRAME_LEVER_PER_HEIGHT = 0.20  # chest pad above the hip axis, ~0.35 m at 1.76 m
CUFF_AREA_M2 = 0.012  # one thigh cuff, 12 x 10 cm
PAD_AREA_M2 = 0.015  # chest pad, 15 x 10 cm


def _window_mask(t: np.ndarray, cycles: list[dict]) -> np.ndarray:
    m = np.zeros(len(t), bool)
    for c in cycles:
        m |= (t >= c["start_s"]) & (t < c["end_s"])
    return m


def interaction_measures(ts, summary: dict, mask: np.ndarray) -> dict[str, float]:
    """The response model's measures over ``mask`` (the lifting cycles).

    Strap forces are the trial's logged coupling-constraint forces (``cuff_force_l/r_n``,
    ``chest_force_n``; older trial folders without them fall back to |hip torque| / lever);
    pressure = force / contact area,
    interaction power = hip torque x (-trunk flexion rate) (negative while the human flexes
    against the assistance), misalignment 0 (the default exoskeleton fit), motion deviation =
    RMS tracking error. All over ``mask`` (the lifting cycles).
    """
    h = float(summary["subject"]["height_m"])
    t = ts["time_s"].to_numpy(float)
    if not mask.any():
        mask = np.ones(len(t), bool)
    tau = ts["exo_hip_torque_nm"].to_numpy(float)
    tau = np.where(np.isfinite(tau), tau, 0.0)
    th = ts["trunk_flexion_rad"].to_numpy(float)
    dth = np.gradient(th, t) if len(t) > 1 else np.zeros_like(th)
    if "cuff_force_l_n" in ts and "chest_force_n" in ts:
        cuff = np.maximum(
            ts["cuff_force_l_n"].to_numpy(float), ts["cuff_force_r_n"].to_numpy(float)
        )
        frame = ts["chest_force_n"].to_numpy(float)
    else:
        cuff = np.abs(tau) / (CUFF_LEVER_PER_HEIGHT * h)
        frame = np.abs(tau) / (FRAME_LEVER_PER_HEIGHT * h)
    power = tau * (-dth)
    pw = power[mask]
    tot = float(np.sum(np.abs(pw)))
    neg = float(np.sum(np.abs(pw[pw < 0])))
    err = ts["tracking_error_rad"].to_numpy(float)[mask] if "tracking_error_rad" in ts else None
    return {
        "cuff_force_peak_n": float(cuff[mask].max()),
        "cuff_force_mean_n": float(cuff[mask].mean()),
        "frame_force_peak_n": float(frame[mask].max()),
        "frame_force_mean_n": float(frame[mask].mean()),
        "pressure_peak_kpa": float(
            max(cuff[mask].max() / CUFF_AREA_M2, frame[mask].max() / PAD_AREA_M2) / 1000.0
        ),
        "hip_misalignment_m": 0.0,
        "negative_power_fraction": neg / tot if tot > 0 else 0.0,
        "motion_deviation_rad": float(np.sqrt(np.mean(err**2))) if err is not None else 0.0,
    }


def _nan(v) -> float:
    return float("nan") if v is None else float(v)


def trial_rows(trial_id: str, summary: dict, ts, subject_id: str) -> list[dict]:
    """results.parquet rows of one trial (before the reductions)."""
    m = summary["metrics"]
    proto, cond = summary["protocol"], summary["condition"]
    cycles = m.get("lift_cycles", [])
    common = {
        "trial_id": trial_id,
        "subject_id": subject_id,
        "protocol": proto,
        "condition": cond,
        "assistance": ASSISTANCE.get(cond, float("nan")),
        "l5s1_moment_peak_nm": _nan(m.get("l5s1_moment_peak_nm")),
        "exo_hip_torque_peak_nm": _nan(m.get("exo_hip_torque_peak_nm")),
        "sea_tracking_rmse_nm": _nan(m.get("sea_tracking_rmse_nm")),
    }
    rows = []
    t = ts["time_s"].to_numpy(float) if ts is not None else None
    if proto == "baseline":
        groups = [(float(summary["payload_kg"]), cycles)]
    else:
        mass = {b["id"]: float(b["mass_kg"]) for b in summary["boxes"]}
        groups = [
            (kg, [c for c in cycles if mass.get(c["box"]) == kg])
            for kg in sorted(set(mass.values()))
        ]
    for kg, cyc in groups:
        mask = _window_mask(t, cyc) if t is not None else None
        meas = interaction_measures(ts, summary, mask) if ts is not None else {}
        for muscle, group in MUSCLE_GROUPS.items():
            if muscle not in m["emg"]:
                continue
            col = f"emg_{muscle}"
            if proto == "validation" and ts is not None and col in ts and mask.any():
                x = ts[col].to_numpy(float)[mask]
                mean, peak, src = float(x.mean()), float(x.max()), "lifting cycles of the box"
            else:
                mean, peak = float(m["emg"][muscle]["mean"]), float(m["emg"][muscle]["peak"])
                src = m.get("emg_window", "trial")
            rows.append(
                {
                    **common,
                    "payload_kg": kg,
                    "muscle": muscle,
                    "muscle_group": group,
                    "mean": mean,
                    "peak": peak,
                    "n_cycles": len(cyc),
                    "emg_window": src,
                    **meas,
                }
            )
    return rows


def decision_rows(trial_id: str, summary: dict, subject_id: str) -> list[dict]:
    """decisions.parquet rows: one per lift of an adaptive trial with perception."""
    per = summary.get("perception")
    if not per:
        return []
    cls = {b["id"]: CLASS_NAMES[int(b["class"])] for b in summary.get("boxes", []) if "class" in b}
    decs = per.get("decisions", [])
    rows = []
    for c in summary["metrics"].get("lift_cycles", []):
        box = c["box"]
        mine = [
            d
            for d in decs
            if d["box_id"] == box
            and d.get("lift_onset_s") is not None
            and abs(d["lift_onset_s"] - c["onset_s"]) < 1e-3
        ]
        on_time = [d for d in mine if d["decided_at_s"] <= c["onset_s"]]
        d = (on_time or mine or [None])[-1]
        true = cls.get(box) or (CLASS_NAMES[d["true_class"]] if d else None)
        rows.append(
            {
                "subject_id": subject_id,
                "trial_id": trial_id,
                "box_id": box,
                "true_class": true,
                "predicted_class": None
                if d is None
                else CLASS_NAMES[int(d["predicted_class"])]
                if 0 <= int(d["predicted_class"]) < 3
                else None,
                "decided_at_s": None if d is None else float(d["decided_at_s"]),
                "lift_onset_s": float(c["onset_s"]),
                "correct_before_onset": bool(d is not None and d["correct_before_onset"]),
            }
        )
    return rows


def _done_trials(out: Path) -> list[tuple[str, str, Path]]:
    """(trial_id, subject_id, folder) of every complete trial, sorted by id."""
    trials = out / "trials"
    try:
        meta = load_campaign(out).get("trials", {})
    except CampaignError:
        meta = {}
    found = []
    if trials.is_dir():
        for p in sorted(trials.iterdir()):
            if p.name.startswith(".") or not trial_complete(p):
                continue
            sid = meta.get(p.name, {}).get("subject_id")
            if sid is None:
                sid = json.loads((p / "summary.json").read_text())["subject"]["id"]
            found.append((p.name, str(sid), p))
    return found


def build_results(out: str | Path) -> list[Path]:
    """Write ``results.parquet`` (and ``decisions.parquet`` where decisions exist) from the
    complete trial folders; rows without a no_exo reference are dropped (reported)."""
    import pandas as pd

    from exolift.experiments.analysis import stats
    from exolift.experiments.analysis.report import _write_parquet_atomic

    out = Path(out)
    rows, decs = [], []
    for tid, sid, folder in _done_trials(out):
        summary = json.loads((folder / "summary.json").read_text())
        tsp = folder / "timeseries.parquet"
        ts = pd.read_parquet(tsp) if tsp.exists() else None
        rows += trial_rows(tid, summary, ts, sid)
        decs += decision_rows(tid, summary, sid)
    if not rows:
        raise CampaignError(f"{out}: no finished trials to build results.parquet from")
    df = pd.DataFrame(rows)
    keys = ["subject_id", "protocol", "payload_kg"]
    ref = df[df["condition"] == "no_exo"][keys].drop_duplicates()
    have = df.merge(ref.assign(_ref=True), on=keys, how="left")["_ref"].fillna(False).to_numpy(bool)
    dropped = sorted(set(df.loc[~have, "trial_id"]))
    df = df[have].reset_index(drop=True)
    if df.empty:
        raise CampaignError(f"{out}: no trial has a finished no_exo reference; nothing to compare")
    df = stats.reductions_vs_noexo(df)
    lead = [
        "trial_id",
        "subject_id",
        "protocol",
        "condition",
        "assistance",
        "payload_kg",
        "muscle",
        "muscle_group",
        "mean",
        "peak",
        "reduction_mean_pct",
        "reduction_peak_pct",
    ]
    df = df[lead + [c for c in df.columns if c not in lead]]
    df = df.sort_values(["trial_id", "payload_kg", "muscle"], kind="stable").reset_index(drop=True)
    written = [_write_parquet_atomic(out / "results.parquet", df)]
    if decs:
        written.append(_write_parquet_atomic(out / "decisions.parquet", pd.DataFrame(decs)))
    if dropped:
        write_json_atomic(
            out / "results_notes.json",
            {"dropped_without_no_exo_reference": dropped},
        )
    else:
        (out / "results_notes.json").unlink(missing_ok=True)
    return written


def build_and_analyse(
    out: str | Path, *, seed: int | None = None, rebuild: bool = True
) -> list[Path]:
    """results.parquet (rebuilt, or only if missing with ``rebuild=False``), then
    ``analyse_campaign`` and ``write_report``."""
    from exolift.experiments.analysis.report import analyse_campaign, write_report

    out = Path(out)
    if seed is None:
        try:
            seed = int(load_campaign(out).get("design", {}).get("seed", 0))
        except CampaignError:
            seed = 0
    written = []
    if rebuild or not (out / "results.parquet").exists():
        written += build_results(out)
    for name in ("questionnaire.parquet", "preferences.parquet"):
        p = out / name
        # tables the response model made for a previous results table are stale now
        if rebuild and p.exists() and _is_model_table(p):
            p.unlink()
    try:
        written += analyse_campaign(out, seed=seed, virtual=True)
        written += write_report(out)
    except ExoliftError:
        raise
    except Exception as exc:  # noqa: BLE001 - a numerical failure deep in a fit: one line
        raise CampaignError(f"the analysis of {out} failed: {one_line(exc)}") from exc
    return written


def _is_model_table(path: Path) -> bool:
    import pandas as pd

    try:
        df = pd.read_parquet(path, columns=["source"])
    except Exception:  # noqa: BLE001 - no source column: not ours, keep it
        return False
    return len(df) == 0 or set(df["source"].astype(str)) == {"model"}
