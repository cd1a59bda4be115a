"""A campaign's design: protocol, conditions, subjects, seeds, and the trial list it plans.

Trial ids and seeds depend only on the design, never on the order trials run in or on the
number of workers.
"""

from __future__ import annotations

import re
import zlib
from dataclasses import asdict, dataclass

import numpy as np

from exolift.errors import ExoliftError, InvalidInputError
from exolift.validate import boolean, number
from exolift.vocabulary import (
    CONDITIONS,
    LEVELS,
    PAYLOADS_KG,
    PROTOCOLS,
    VALIDATION_CONDITIONS,
)

FORMAT = 1


DESIGNS = ("full", "fractional")


#: Fixed order of the conditions in the seed derivation (never reorder: it changes seeds).
_SEED_CONDITIONS = CONDITIONS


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


DEFAULT_SUBJECTS = 12

#: The paper's condition a user controller's trials run on: validation ``adaptive`` (the
#: perception reports the class; a law or cascade commands its own torque, k_pyl = 1), baseline
#: ``strong`` (no perception). See docs/controllers.md, "Bring your own controller".
CONTROLLER_BASE_CONDITION = {"validation": "adaptive", "baseline": "strong"}


class CampaignError(ExoliftError):
    """Bad campaign input or a folder that cannot be used (one line, shown by the CLI)."""


class CampaignInputError(CampaignError, InvalidInputError):
    """A campaign setting of the wrong type or out of its range."""


def _at_least(flag: str, lo, hi, *, integer: bool = True, why: str = ""):
    """``flag`` >= ``lo`` (one message) and <= ``hi`` (another, with the reason)."""

    def check(value):
        v = number(flag, value, integer=integer, ge=lo, error=CampaignInputError)
        return number(flag, v, integer=integer, le=hi, why=why, error=CampaignInputError)

    return check


def _duration(value):
    v = number("--duration-s", value, gt=0.0, error=CampaignInputError)
    return number(
        "--duration-s", v, le=3600.0, why="an hour of simulated time", error=CampaignInputError
    )


#: CampaignDesign field -> check (named by the command-line flag that sets it).
_DESIGN_RULES = {
    "subjects": _at_least("--subjects", 1, 1000, why="a cohort of 1000 runs for days"),
    "seed": _at_least("--seed", 0, 2**63 - 1, why="a random seed"),
    "cohort_seed": _at_least("--cohort-seed", 0, 2**63 - 1, why="a random seed"),
    "duration_s": _duration,
    "cycles": _at_least("--cycles", 1, 200, why="200 cycles take 20 min at 20 bpm"),
    "rounds": _at_least("--rounds", 1, 100, why="each box lifted once per round"),
    "held_out_boxes": lambda v: boolean("--held-out-boxes", v, error=CampaignInputError),
}
_OPTIONAL = ("duration_s", "cycles", "rounds")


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
    #: the vision pipeline's classifier and detector heads (``vision``, ``fused``); None: the
    #: trial's defaults (:class:`experiments.trial.options.TrialOptions`)
    perception_head: str | None = None
    perception_detector: str | None = None
    #: user controllers compared beside the paper's conditions: ``{"spec":
    #: "package.module:Factory", "kwargs": {...}}`` each; the condition is named ``spec``
    controllers: tuple = ()

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise CampaignError(f"unknown protocol {self.protocol!r}; use baseline or validation")
        if self.design not in DESIGNS:
            raise CampaignError(f"unknown design {self.design!r}; use full or fractional")
        if self.design == "fractional" and self.protocol != "baseline":
            raise CampaignError("--design fractional applies to the baseline protocol only")
        from exolift.experiments.trial.options import PERCEPTION_MODES

        if self.perception not in PERCEPTION_MODES:
            raise CampaignError(
                f"unknown perception {self.perception!r}; use {', '.join(PERCEPTION_MODES)}"
            )
        from exolift.perception.pipeline import CLASSIFIER_HEADS, DETECTOR_HEADS

        for name, flag, known in (
            ("perception_head", "--perception-head", CLASSIFIER_HEADS),
            ("perception_detector", "--perception-detector", tuple(DETECTOR_HEADS)),
        ):
            value = getattr(self, name)
            if value is not None and value not in known:
                raise CampaignInputError(
                    f"{flag} {value!r} is not one of {', '.join(known)}; pick one of them"
                )
        for name, rule in _DESIGN_RULES.items():
            value = getattr(self, name)
            if value is not None or name not in _OPTIONAL:
                object.__setattr__(self, name, rule(value))
        object.__setattr__(self, "controllers", _check_controllers(self.controllers))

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
        d = asdict(self)
        d["controllers"] = [
            {"spec": c["spec"], "kwargs": dict(c["kwargs"])} for c in self.controllers
        ]
        if not d["controllers"]:  # campaigns without user controllers keep their old design
            del d["controllers"]
        for key in ("perception_head", "perception_detector"):
            if d[key] is None:  # (likewise: the trial defaults, as before the choice)
                del d[key]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> CampaignDesign:
        names = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in names})

    def controller(self, condition: str) -> dict | None:
        """``{"spec", "kwargs"}`` of a controller condition (None: a paper condition)."""
        for c in self.controllers:
            if c["spec"] == condition:
                return c
        return None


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


def _check_controllers(value) -> tuple:
    """``controllers``: ``{"spec", "kwargs"}`` entries (or bare spec strings), distinct specs."""
    from exolift.controllers.interface import check_spec

    if not isinstance(value, list | tuple):
        raise CampaignInputError(
            f"controllers must be a list of package.module:Factory specs, got {value!r}"
        )
    out, seen = [], set()
    for c in value:
        if isinstance(c, str):
            c = {"spec": c, "kwargs": {}}
        if not isinstance(c, dict) or set(c) - {"spec", "kwargs"} or "spec" not in c:
            raise CampaignInputError(
                f"controller entry {c!r} must be {{'spec': 'package.module:Factory', 'kwargs': "
                "{...}}"
            )
        spec = check_spec(c["spec"])
        kwargs = c.get("kwargs") or {}
        if not isinstance(kwargs, dict):
            raise CampaignInputError(f"controller {spec}: kwargs {kwargs!r} must be a table")
        if spec in seen:
            raise CampaignInputError(f"--controller {spec} is named twice; name each once")
        seen.add(spec)
        out.append({"spec": spec, "kwargs": dict(kwargs)})
    return tuple(out)


def conditions(design: CampaignDesign) -> list[tuple[str, float | None]]:
    """(condition, payload) per subject, in a fixed order: the paper's, then one condition per
    user controller (named by its spec; baseline: at each payload)."""
    specs = [c["spec"] for c in design.controllers]
    if design.protocol == "validation":
        return [(c, None) for c in (*VALIDATION_CONDITIONS, *specs)]
    if design.design == "fractional":
        paper = list(FRACTIONAL_CONDITIONS)
    else:
        paper = [("no_exo", kg) for kg in PAYLOADS_KG] + [
            (lvl, kg) for lvl in LEVELS for kg in PAYLOADS_KG
        ]
    return paper + [(s, kg) for s in specs for kg in PAYLOADS_KG]


def is_controller_condition(condition: str) -> bool:
    """A user controller's condition (its ``package.module:Factory`` spec)?"""
    return condition not in CONDITIONS and ":" in condition


def trial_id(protocol: str, subject: int, condition: str, payload_kg: float | None) -> str:
    """``baseline-s03-strong-15kg`` / ``validation-s03-adaptive`` /
    ``validation-s03-mylab.laws-EmgLaw`` (a controller's spec, ``:`` -> ``-``): the trial
    folder's name."""
    base = f"{protocol}-s{subject:02d}-{re.sub(r'[^A-Za-z0-9_.-]', '-', condition)}"
    return base if payload_kg is None else f"{base}-{payload_kg:g}kg"


def _condition_index(condition: str) -> int:
    if condition in _SEED_CONDITIONS:
        return _SEED_CONDITIONS.index(condition)
    # a user controller: past the paper's conditions, from its spec alone
    return len(_SEED_CONDITIONS) + zlib.crc32(condition.encode())


def trial_seed(
    campaign_seed: int, protocol: str, subject: int, condition: str, payload_kg: float | None
) -> int:
    """A 31-bit seed from (campaign seed, protocol, subject, condition, payload) only."""
    ss = np.random.SeedSequence(
        [
            int(campaign_seed),
            PROTOCOLS.index(protocol),
            int(subject),
            _condition_index(condition),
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
    from exolift.experiments.campaign.cohort import virtual_subject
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
