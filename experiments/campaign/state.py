"""A campaign folder's state: ``campaign.json``, finished and unfinished trial folders, resuming."""

from __future__ import annotations

import datetime as _dt
import json
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from exolift.experiments.campaign.design import (
    FORMAT,
    CampaignDesign,
    CampaignError,
    conditions,
)
from exolift.io import atomic_dir, write_text_atomic
from exolift.provenance import provenance

STATUSES = ("pending", "running", "done", "failed")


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
