"""Everything about a trial beyond what :class:`TrialSpec` fixes.

:class:`TrialOptions` (controller, perception, IMU, outputs) and the ``--config`` TOML loader.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from exolift.controllers.faults import FaultSpec, parse_faults
from exolift.controllers.law import LawParams
from exolift.experiments.trial.spec import TrialError
from exolift.sim.motion import MotionParams
from exolift.vocabulary import ABLATIONS, PERCEPTION_MODES

#: Muscles the paper measured (the contract's minimum).
PAPER_MUSCLES = ("esl_l", "esl_r", "esi_l", "esi_r", "bf_l", "bf_r", "rf_l", "rf_r")


#: The paper's offline confusion matrix is not published; this one reproduces its reported
#: per-class precision roughly (rows: true light/medium/heavy) for ``--perception confusion``.
DEFAULT_CONFUSION = ((0.85, 0.12, 0.03), (0.12, 0.76, 0.12), (0.03, 0.11, 0.86))


@dataclass
class TrialOptions:
    """Everything about a trial that :class:`TrialSpec` does not fix.

    The spec holds what the simulation is (protocol, condition, payload, subject, seeds,
    motion, rates, boxes); these options hold how it is driven, perceived and recorded.
    Loaded with the spec's own settings by :func:`load_config`.
    """

    perception: str = "oracle"
    perception_latency_s: float = 0.1
    perception_jitter_s: float = 0.0
    perception_dropout: float = 0.0
    confusion_matrix: tuple = DEFAULT_CONFUSION
    ablations: tuple[str, ...] = ()
    drive: str = "controller"  # or "prescribed": ideal hip torque, peak_nm * sin(trunk flexion)
    prescribed_peak_nm: float = 20.0
    law: LawParams = field(default_factory=LawParams)
    imu_noise: bool = True
    #: faults injected in closed loop (``[[faults]]`` tables, :mod:`exolift.controllers.faults`)
    faults: tuple[FaultSpec, ...] = ()
    video: bool = False
    rerun: bool = False
    video_fps: float = 30.0
    video_size: tuple[int, int] = (640, 480)

    def __post_init__(self) -> None:
        if self.perception not in PERCEPTION_MODES:
            raise TrialError(
                f"unknown perception {self.perception!r}; use one of {', '.join(PERCEPTION_MODES)}"
            )
        bad = [a for a in self.ablations if a not in ABLATIONS]
        if bad:
            raise TrialError(f"unknown ablation {bad[0]!r}; use any of {', '.join(ABLATIONS)}")
        if self.drive not in ("controller", "prescribed"):
            raise TrialError(f"unknown drive {self.drive!r}; use controller or prescribed")


#: Keys of the ``[trial]`` section that set :class:`TrialSpec` fields, not options.
SPEC_TRIAL_KEYS = ("physics_dt_s", "log_hz", "held_out_boxes", "human_control_hz")


@dataclass(frozen=True)
class TrialConfig:
    """A ``--config`` file: the options, and the :class:`TrialSpec` fields it sets."""

    options: TrialOptions = field(default_factory=TrialOptions)
    #: TrialSpec field -> value (``motion`` from ``[motion]``, the rates and boxes from ``[trial]``)
    spec: dict = field(default_factory=dict)


def load_config(path: str | Path, base: TrialOptions | None = None) -> TrialConfig:
    """A TOML file's options and spec settings (unknown sections or keys name themselves).

    Sections ``[motion]`` (:class:`MotionParams`), ``[law]`` (:class:`LawParams`), ``[imu]``
    (``noise``), ``[perception]`` (``mode``, ``latency_s``, ``jitter_s``, ``dropout``) and
    ``[trial]`` (the fields of :class:`TrialOptions` and :data:`SPEC_TRIAL_KEYS`).
    """
    path = Path(path)
    if not path.is_file():
        raise TrialError(f"config file {path} does not exist; pass an existing --config FILE.toml")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise TrialError(f"config file {path} is not valid TOML ({exc}); fix its syntax") from exc
    opts = base or TrialOptions()
    known = {f.name for f in fields(TrialOptions)}
    changes: dict = {}
    spec: dict = {}
    for section, table in raw.items():
        if section == "motion":
            spec["motion"] = _replace_checked(MotionParams(), table, "motion", path)
        elif section == "faults":
            changes["faults"] = parse_faults(table, source=str(path))
        elif section == "law":
            changes["law"] = _replace_checked(opts.law, table, "law", path)
        elif section in ("trial", "perception", "imu"):
            for k, v in table.items():
                key = (
                    k if section == "trial" else f"{section}_{k}" if section == "perception" else k
                )
                if section == "perception" and k == "mode":
                    key = "perception"
                if section == "imu" and k == "noise":
                    key = "imu_noise"
                if section == "trial" and key in SPEC_TRIAL_KEYS:
                    spec[key] = v
                    continue
                if key not in known:
                    raise TrialError(f"{path}: unknown key {k!r} in [{section}]")
                changes[key] = tuple(v) if isinstance(v, list) else v
        else:
            raise TrialError(
                f"{path}: unknown section [{section}]; "
                "use motion, law, imu, perception, trial or [[faults]]"
            )
    return TrialConfig(options=replace(opts, **changes), spec=spec)


def _replace_checked(obj, table: dict, section: str, path: Path):
    names = {f.name for f in fields(obj)}
    for k in table:
        if k not in names:
            raise TrialError(
                f"{path}: unknown key {k!r} in [{section}]; known: {', '.join(sorted(names))}"
            )
    return replace(obj, **table)
