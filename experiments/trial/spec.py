"""What a trial runs: :class:`TrialSpec` (protocol, condition, payload, subject, seeds, rates)."""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

from exolift.errors import ExoliftError, InvalidInputError
from exolift.sim.anthropometry import MEAN_SUBJECT, Subject
from exolift.sim.motion import MotionParams
from exolift.validate import boolean, check_fields, choice, number, optional, shown
from exolift.vocabulary import CONDITIONS, PAYLOADS_KG, PROTOCOLS

#: The paper's protocols plus ``hold`` (a static hold of a posture, for the checks).
TRIAL_PROTOCOLS = (*PROTOCOLS, "hold")


class TrialError(ExoliftError):
    """Bad trial settings."""


class TrialInputError(TrialError, InvalidInputError):
    """A trial setting of the wrong type or out of its range (also a ``ValueError``)."""


#: The largest seed accepted (seeds are stored as int64 in the tables).
MAX_SEED = 2**63 - 1


def _num(**kw):
    return lambda key, value: number(key, value, error=TrialInputError, **kw)


def _instance(cls, hint: str):
    def check(key, value):
        if not isinstance(value, cls):
            raise TrialInputError(f"{key} must be a {cls.__name__}, got {shown(value)}; {hint}")
        return value

    return check


def _text(key, value):
    if not isinstance(value, str) or not value:
        raise TrialInputError(f"{key} must be a non-empty name, got {shown(value)}; pass a name")
    return value


@dataclass(frozen=True)
class TrackingGains:
    """Computed-torque feedback: natural frequency (rad/s) and damping ratio of the error."""

    omega_n: float = 20.0
    zeta: float = 1.0


@dataclass
class TrialSpec:
    """What a trial runs. ``exo_drive`` decides what drives the exoskeleton (see ExoDrive)."""

    protocol: str = "baseline"
    condition: str = "no_exo"
    payload_kg: float = 10.0
    #: default: the paper's cohort mean, the same subject as the command line's default
    subject: Subject = MEAN_SUBJECT
    seed: int = 0
    motion: MotionParams = field(default_factory=MotionParams)
    #: 0.001 (default); 0.002 runs the multi-rate SEA (its 1 kHz loop sub-stepped against a
    #: plant of the rotor and spring, controllers/plant.py), with log_hz 100 or 250 and
    #: human_control_hz <= 500
    physics_dt_s: float = 0.001
    log_hz: float = 200.0
    tracking: TrackingGains = field(default_factory=TrackingGains)
    box_type: str | None = None  # baseline: the box's type (default: first training type)
    hold_depth: float = 0.5  # "hold" protocol (static hold of a posture, for checks): depth
    #: rate of the computed-torque update of the human: the SEA loop's 1 kHz. At 250 Hz the
    #: exoskeleton's torque changes within a held update and the tracking degrades (mean
    #: subject, 15 kg, strong: RMS 0.0140 vs 0.0042 rad without the exoskeleton, lumbar up to
    #: 6.3 deg off the reference; walking in the validation protocol: ankle 7.1 deg); at 1 kHz
    #: both match the no-exoskeleton trial (0.0041 rad, 0.32 deg; walking 0.18 deg), issue 12
    human_control_hz: float = 1000.0
    #: seed of the subject's own way of moving and of its calibration (None: from the subject's
    #: id and body), so a subject lifts alike in all its conditions; ``seed`` drives the noise
    subject_seed: int | None = None
    #: validation boxes of the held-out types and layouts (never seen by the vision models)
    held_out_boxes: bool = False
    #: a recorded motion (OpenSim .mot, sim/recorded.py) to track instead of the scripted one
    motion_file: str | None = None

    def __post_init__(self) -> None:
        check_fields(self, _SPEC_RULES)
        self._check_names()
        self._check_rates()

    def _check_names(self) -> None:
        if self.protocol not in TRIAL_PROTOCOLS:
            raise TrialError(f"unknown protocol {self.protocol!r}; use baseline or validation")
        if self.condition not in CONDITIONS:
            raise TrialError(
                f"unknown condition {self.condition!r}; use one of {', '.join(CONDITIONS)}"
            )
        if self.protocol != "validation" and self.payload_kg not in PAYLOADS_KG:
            raise TrialInputError(
                f"payload {self.payload_kg:g} kg is not one of 5, 10, 15; pass --payload-kg 5|10|15"
            )

    def _check_rates(self) -> None:
        if self.log_hz > 1.0 / self.physics_dt_s * (1 + 1e-9):
            raise TrialInputError(
                f"log_hz = {self.log_hz:g} Hz is faster than the physics rate "
                f"{1 / self.physics_dt_s:g} Hz (physics_dt_s = {self.physics_dt_s:g} s); "
                "choose e.g. 100 or 200 Hz"
            )
        steps_per_ctl = 1.0 / (self.physics_dt_s * self.human_control_hz)
        if abs(steps_per_ctl - round(steps_per_ctl)) > 1e-9 or round(steps_per_ctl) < 1:
            raise TrialInputError(
                f"human_control_hz = {self.human_control_hz:g} Hz is not an integer divisor of "
                f"the physics rate {1 / self.physics_dt_s:g} Hz (physics_dt_s = "
                f"{self.physics_dt_s:g} s); choose e.g. 250 or 500 Hz"
            )
        steps_per_log = 1.0 / (self.physics_dt_s * self.log_hz)
        if abs(steps_per_log - round(steps_per_log)) > 1e-9 or round(steps_per_log) < 1:
            eg = "100 or 250" if self.physics_dt_s > 0.001 else "100 or 200"
            raise TrialInputError(
                f"log_hz = {self.log_hz:g} Hz is not an integer divisor of the physics rate "
                f"{1 / self.physics_dt_s:g} Hz (physics_dt_s = {self.physics_dt_s:g} s); "
                f"choose e.g. {eg} Hz"
            )

    @property
    def exo(self) -> bool:
        return self.condition != "no_exo"

    @property
    def motion_seed(self) -> int:
        if self.subject_seed is not None:
            return int(self.subject_seed)
        key = f"{self.subject.id}|{self.subject.height_m:.6f}|{self.subject.mass_kg:.6f}"
        return zlib.crc32(key.encode())


#: The multi-rate physics step (issue 15): the 1 kHz SEA loop sub-stepped twice per step
#: (controllers/plant.py). Not coarser: the grasp welds' solref time constant (5 ms,
#: scenario.compile_scene) must be at least two physics steps (MuJoCo's ``refsafe`` clamps a
#: shorter one to two steps, softening the weld), and the 100 Hz IMU and law must fall on
#: physics steps (3 or 4 ms would put them between).
MULTIRATE_DT_S = 0.002


def _check_physics_dt(key, value):
    """The physics step must host the controllers' 1 kHz SEA loop (an integer number of steps
    per loop tick; :class:`exolift.controllers.rates.Rates`), or be the multi-rate step
    :data:`MULTIRATE_DT_S` (the loop sub-stepped)."""
    dt = number(
        key,
        value,
        error=TrialInputError,
        ge=1e-5,
        le=MULTIRATE_DT_S,
        why="s; the SEA loop runs at 1 kHz (0.002: sub-stepped), and below 10 us a trial takes "
        "hours",
    )
    if abs(dt - MULTIRATE_DT_S) <= 1e-12:
        return dt
    per_sea = 1.0 / (dt * 1000.0)
    if abs(per_sea - round(per_sea)) > 1e-6 * per_sea:
        raise TrialInputError(
            f"{key} = {dt:g} s gives a physics rate of {1 / dt:g} Hz, not a multiple of the "
            "controllers' 1000 Hz SEA loop; choose e.g. 0.001 or 0.0005 (or 0.002: the SEA "
            "loop sub-stepped)"
        )
    return dt


#: TrialSpec field -> check (the names and the rates' consistency are checked after).
_SPEC_RULES = {
    "protocol": lambda k, v: choice(k, v, TRIAL_PROTOCOLS, what="protocol", error=TrialInputError),
    "condition": lambda k, v: choice(k, v, CONDITIONS, what="condition", error=TrialInputError),
    "payload_kg": _num(ge=0.0, le=50.0, why="kg, a box"),
    "subject": _instance(Subject, "build it with exolift.sim.anthropometry.Subject"),
    "seed": _num(integer=True, ge=0, le=MAX_SEED, why="a random seed"),
    "motion": _instance(MotionParams, "set it with a [motion] section"),
    "physics_dt_s": _check_physics_dt,
    "log_hz": _num(ge=1.0, le=1000.0, why="rows per second of timeseries.parquet"),
    "tracking": _instance(TrackingGains, "build it with TrackingGains"),
    "box_type": optional(_text),
    "hold_depth": _num(ge=0.0, le=1.0, why="fraction of the full lowering"),
    "human_control_hz": _num(ge=50.0, le=2000.0, why="computed-torque update rate, Hz"),
    "subject_seed": optional(_num(integer=True, ge=0, le=MAX_SEED, why="a random seed")),
    "held_out_boxes": lambda k, v: boolean(k, v, error=TrialInputError),
}
