"""A campaign folder's state: ``campaign.json``, finished and unfinished trial folders, resuming."""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import json
import os
import re
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from exolift.experiments.campaign.design import (
    FORMAT,
    CampaignDesign,
    CampaignError,
    conditions,
)
from exolift.io import (
    atomic_dir,
    check_output,
    read_marker,
    special_path,
    write_marker,
    write_text_atomic,
)
from exolift.provenance import provenance

STATUSES = ("pending", "running", "done", "failed")

#: The lock file inside a campaign folder while a campaign runs there (holds the runner's pid).
LOCK = ".exolift-lock"


def one_line(exc: BaseException) -> str:
    """An exception as one line: ``DivergenceError: t=12.9 s: tracking lost ...``."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def write_files_atomic(out: Path, files: dict[str, bytes]) -> None:
    """A trial folder from shipped files, atomically (the same layout a worker writes)."""
    with atomic_dir(out) as tmp:
        for name, data in files.items():
            if "/" in name or name.startswith("."):
                raise CampaignError(f"refusing to write odd trial file name {name!r}")
            (tmp / name).write_bytes(data)


def write_json_atomic(path: Path, obj) -> None:
    """``campaign.json`` and other campaign files, atomically."""
    write_text_atomic(path, json.dumps(obj, indent=2))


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
            "versions": provenance(),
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


def _legacy_campaign(out: Path) -> bool:
    """A campaign folder written before exolift marked its folders (``campaign.json`` says so)."""
    try:
        info = json.loads((out / "campaign.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(info, dict) and info.get("kind") == "exolift campaign"


def check_campaign_out(
    out: str | Path,
    *,
    resume: bool = False,
    overwrite: bool = False,
    size_bytes: int = 0,
    flag: str = "--out",
) -> Path:
    """Refuse, before anything is written, a campaign folder exolift may not use; returns it.

    Allowed: a new or empty folder; a campaign folder exolift wrote, with ``resume`` (finish
    it) or ``overwrite`` (start again); another folder exolift wrote, with ``overwrite``. A
    folder exolift did not write, a file, the current or the home folder are refused
    (:func:`exolift.io.check_output`), as is too little free space for ``size_bytes``.
    """
    out = Path(out)
    mine = out.is_dir() and not out.is_symlink() and special_path(out.resolve()) is None
    if mine and read_marker(out) is None and _legacy_campaign(out):
        write_marker(out, kind="campaign")  # exolift's own campaign folder from before markers
    marker = read_marker(out) if mine else None
    if marker is None:
        return check_output(out, overwrite=overwrite, size_bytes=size_bytes, flag=flag)
    if marker.get("kind") != "campaign" and not overwrite:
        raise CampaignError(
            f"{flag} {out} holds exolift {marker.get('kind', 'output')} output, not a campaign; "
            "pass --overwrite to replace it or choose another folder"
        )
    check_output(out, overwrite=True, size_bytes=size_bytes, flag=flag)
    if (out / "campaign.json").exists() and not (resume or overwrite):
        raise CampaignError(
            f"{out} already holds a campaign; pass --resume to finish it, --overwrite to "
            "start it again, or choose another --out"
        )
    return out


@contextlib.contextmanager
def campaign_lock(out: str | Path) -> Iterator[Path]:
    """Hold the campaign folder ``out`` (created if new) for this process while the block runs.

    An exclusive ``flock`` on ``out/.exolift-lock``, which holds this process's pid; a second
    runner (or a ``--resume`` of a running campaign) is refused with a :class:`CampaignError`
    naming the holder's pid. The lock goes with the process, however it ends.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / LOCK
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
            raise CampaignError(
                f"{out} is in use by a running campaign (pid {pid}); wait for it to finish or "
                f"stop it (kill {pid}) before running or resuming this campaign"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        try:
            yield path
        finally:
            os.ftruncate(fd, 0)
    finally:
        os.close(fd)


def _empty_folder(out: Path) -> None:
    """Remove everything in ``out`` but its lock (``--overwrite`` of a campaign folder)."""
    for p in out.iterdir():
        if p.name == LOCK:
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def open_campaign(
    out: Path, design: CampaignDesign, *, resume: bool, overwrite: bool = False
) -> CampaignState:
    """The folder's state: new, or the existing one on ``--resume`` (same design only).

    With ``overwrite`` (and no ``resume``) a campaign folder exolift wrote is emptied and
    started again. A folder exolift did not write is refused (:func:`check_campaign_out`).
    Call it holding :func:`campaign_lock`.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise CampaignError(f"--out {out} is a file; pass a folder")
    check_campaign_out(out, resume=resume, overwrite=overwrite)
    existing = out / "campaign.json"
    state = CampaignState(path=existing, design=design, created=_now())
    if out.is_dir() and overwrite and not resume:
        _empty_folder(out)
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
    (out / "trials").mkdir(parents=True, exist_ok=True)
    if read_marker(out) is None:
        write_marker(out, kind="campaign")
    return state
