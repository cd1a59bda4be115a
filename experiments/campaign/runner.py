"""``exolift campaign``: many trials of a virtual cohort, in parallel, resumable; and the
campaign's tables (``results.parquet``, ``decisions.parquet``) for the analysis.

A campaign folder (docs/campaigns.md):

* ``campaign.json``: the design (protocol, design, subjects, seeds, perception, motion
  settings), and each trial's subject, condition, payload, seed and status
  (``pending`` / ``running`` / ``done`` / ``failed`` with its one-line error); rewritten
  atomically after every change.
* ``trials/<trial_id>/``: one trial folder each (``summary.json``, ``timeseries.parquet``),
  written atomically by :func:`exolift.experiments.trial.write_trial`.
* ``results.parquet`` (+ ``decisions.parquet`` for the validation), then the analysis
  (``optimization.json`` / ``stats.json``, ``report.md``, ``figures/``).

Trial ids and seeds depend only on (campaign seed, subject, condition, payload), never on the
order trials run in or on the number of workers, so a resumed or re-run campaign with the same
design gives the same trials. Where the trials run is a :mod:`.backends` backend.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from exolift.errors import ExoliftError
from exolift.experiments.campaign.backends import Backend
from exolift.experiments.campaign.design import CampaignDesign, TrialTask, plan, preflight
from exolift.experiments.campaign.state import (
    _clean_debris,
    _now,
    campaign_lock,
    check_campaign_out,
    load_campaign,
    one_line,
    open_campaign,
    trial_complete,
    write_files_atomic,
)
from exolift.experiments.campaign.tables import build_and_analyse, trial_problem
from exolift.io import HIDDEN

#: A rough size of one trial folder (for the free-space check before a campaign starts).
TRIAL_BYTES = 5_000_000


def default_trial_fn(spec, opts):
    """The real trial (:func:`experiments.run_trial.run_trial`)."""
    from exolift.experiments.trial.run import run_trial

    return run_trial(spec, opts)


def run_order(tasks: list[TrialTask]) -> list[TrialTask]:
    """The queue: subject by subject (plan order), and within a subject the trials with the
    exoskeleton before ``no_exo`` (they run the controller cascade too, so they are the longer
    ones: longest first keeps the short trials for the end of the campaign)."""
    return sorted(tasks, key=lambda t: (t.subject, t.condition == "no_exo"))


def pick_task(queue: list[TrialTask], last_subject: int | None, running: set[int]) -> int:
    """Index in ``queue`` of the next trial for a worker that last ran ``last_subject``, while
    the other workers run ``running``'s subjects.

    A worker keeps to its subject (its memoised calibration, ``calibrate_subject``, is then
    reused); when that subject is done it takes the subject with the most trials left that no
    other worker has started, and only when none is left helps with the one with the most
    trials left. So each subject is calibrated by as few workers as the end of the campaign
    allows, and the load stays balanced. Ties go to plan order."""
    if last_subject is not None:
        for i, t in enumerate(queue):
            if t.subject == last_subject:
                return i
    left: dict[int, int] = {}
    first: dict[int, int] = {}
    for i, t in enumerate(queue):
        left[t.subject] = left.get(t.subject, 0) + 1
        first.setdefault(t.subject, i)
    fresh = [s for s in left if s not in running]
    pool = fresh or list(left)
    best = max(pool, key=lambda s: (left[s], -first[s]))
    return first[best]


def _heads(d: CampaignDesign) -> dict:
    """The design's vision heads as TrialOptions fields (the trial defaults where unset)."""
    out = {}
    if d.perception_head is not None:
        out["perception_head"] = d.perception_head
    if d.perception_detector is not None:
        out["perception_detector"] = d.perception_detector
    return out


def task_spec(task: dict, design: dict):
    """The :class:`TrialSpec` and :class:`TrialOptions` of a planned trial."""
    from exolift.experiments.campaign.cohort import virtual_subject
    from exolift.experiments.trial.options import TrialOptions
    from exolift.experiments.trial.spec import TrialSpec

    d = CampaignDesign.from_dict(design)
    motion = d.motion()
    condition = task["condition"]
    user = d.controller(condition)
    if user is None:
        opts = TrialOptions(perception=d.perception, **_heads(d))
    else:  # a user controller: rebuilt here, in the worker, from its spec and kwargs
        from exolift.experiments.campaign.design import CONTROLLER_BASE_CONDITION

        opts = TrialOptions(
            perception=d.perception,
            controller=user["spec"],
            controller_kwargs=user["kwargs"],
            **_heads(d),
        )
        condition = CONTROLLER_BASE_CONDITION[d.protocol]
    spec = TrialSpec(
        protocol=d.protocol,
        condition=condition,
        payload_kg=10.0 if task["payload_kg"] is None else float(task["payload_kg"]),
        subject=virtual_subject(task["subject"], cohort_seed=d.cohort_seed),
        seed=int(task["seed"]),
        motion=motion,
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
        from exolift.experiments.trial.outputs import write_trial

        spec, opts = task_spec(task, design)
        run = (trial_fn or default_trial_fn)(spec, opts)
        if spec.condition != task["condition"]:  # a user controller: its condition by name
            summary = run["summary"]
            summary["condition"] = task["condition"]
            summary["base_condition"] = spec.condition
        files = None
        if trials_dir is not None:
            write_trial(Path(trials_dir) / tid, run)
        else:
            with tempfile.TemporaryDirectory(prefix="exolift-trial-") as tmp:
                out = Path(tmp) / tid
                write_trial(out, run)
                files = {
                    p.name: p.read_bytes()
                    for p in sorted(out.iterdir())
                    if p.is_file() and p.name not in HIDDEN
                }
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
    #: trial id -> why its finished-looking folder did not validate (redone on --resume)
    redone_invalid: dict[str, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.failed == 0 and self.analysis_error is None


def run_campaign(
    out: str | Path,
    design: CampaignDesign,
    backend: Backend,
    *,
    resume: bool = False,
    overwrite: bool = False,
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

    ``out`` is new, or a campaign folder exolift wrote (finished with ``resume``, started again
    with ``overwrite``); anything else is refused before any work (:func:`check_campaign_out`).
    The folder is locked while the campaign runs (:func:`campaign_lock`): a second runner is
    refused with the pid of the first.
    """
    out = Path(out)
    t0 = time.perf_counter()
    preflight(design)
    tasks = plan(design)
    check_campaign_out(out, resume=resume, overwrite=overwrite, size_bytes=len(tasks) * TRIAL_BYTES)
    with campaign_lock(out):
        state = open_campaign(out, design, resume=resume, overwrite=overwrite)
        return _run_locked(
            out, state, tasks, design, backend, t0, resume, trial_fn, analyse, progress, stop_after
        )


def _run_locked(
    out: Path,
    state,
    tasks: list[TrialTask],
    design: CampaignDesign,
    backend: Backend,
    t0: float,
    resume: bool,
    trial_fn: Callable | None,
    analyse: bool,
    progress: bool,
    stop_after: int | None,
) -> CampaignOutcome:
    from exolift.experiments.progress import Progress

    trials_dir = out / "trials"
    debris = _clean_debris(trials_dir)
    todo: list[TrialTask] = []
    skipped = 0
    invalid: dict[str, str] = {}  # finished-looking folders that do not validate: redone
    old_trials = load_campaign(out).get("trials", {}) if resume and state.path.exists() else {}
    for task in tasks:
        folder = trials_dir / task.trial_id
        prev = old_trials.get(task.trial_id, {})
        entry = {**task.to_dict(), "status": "pending", "error": None, "wall_s": None}
        done = resume and trial_complete(folder)
        problem = trial_problem(folder) if done else None  # a tampered or corrupt folder
        if done and problem is None:
            entry.update(status="done", wall_s=prev.get("wall_s"))
            skipped += 1
        else:
            if problem is not None:
                invalid[task.trial_id] = problem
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
            "redone_invalid": invalid,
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
    queue = run_order(todo)
    slot_of: dict[cf.Future, int] = {}
    last_subject: list[int | None] = [None] * backend.workers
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
                    busy = set(slot_of.values())
                    slot = next(i for i in range(backend.workers) if i not in busy)
                    running = {t.subject for t in in_flight.values()}
                    task = queue.pop(pick_task(queue, last_subject[slot], running))
                    last_subject[slot] = task.subject
                    state.set(task.trial_id, status="running", started=_now())
                    kw = {"slot": slot} if backend.slots else {}
                    try:
                        fut = backend.submit(
                            execute_trial, task.to_dict(), design_d, dest, trial_fn, **kw
                        )
                    except Exception as exc:  # noqa: BLE001 - e.g. a broken pool
                        fut = cf.Future()
                        fut.set_exception(exc)
                    in_flight[fut] = task
                    slot_of[fut] = slot
                if not in_flight:
                    break
                done, _ = cf.wait(list(in_flight), return_when=cf.FIRST_COMPLETED)
                for fut in done:
                    task = in_flight.pop(fut)
                    slot_of.pop(fut)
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
        redone_invalid=invalid,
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
