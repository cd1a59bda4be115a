"""Everything about a trial beyond what :class:`TrialSpec` fixes.

:class:`TrialOptions` (controller, perception, IMU, outputs) and the ``--config`` TOML loader.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from exolift.controllers.faults import FaultSpec, parse_faults
from exolift.controllers.law import _LAW_RULES, LawParams
from exolift.errors import ExoliftError
from exolift.experiments.trial.spec import _SPEC_RULES, TrialError, TrialInputError, TrialSpec
from exolift.perception.pipeline import CLASSIFIER_HEADS, DEFAULT_HEAD, DETECTOR_HEADS
from exolift.sim.motion import _MOTION_RULES, MotionParams
from exolift.validate import boolean, check_fields, choice, number, shown, string_list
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
    #: payload classifier head of the vision pipeline (``[perception] head``; ``vision`` and
    #: ``fused``): counting (:data:`perception.pipeline.DEFAULT_HEAD`), cnn or attention
    #: (:data:`perception.pipeline.CLASSIFIER_HEADS`)
    perception_head: str = DEFAULT_HEAD
    #: detector head of the vision pipeline (``[perception] detector``): shipped or dr
    perception_detector: str = "shipped"
    #: abstain on boxes the opacity gate calls opaque (``[perception] opacity_gate``; ``vision``
    #: and ``fused``; :class:`perception.opacity.OpacityGate`)
    perception_opacity_gate: bool = True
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
    #: a user controller, ``package.module:Factory`` (``--controller``; docs/controllers.md,
    #: "Bring your own controller"); None: the paper's
    controller: str | None = None
    #: keyword arguments of the controller's factory (the ``[controller]`` table)
    controller_kwargs: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_fields(self, _OPTION_RULES)


def _num(**kw):
    return lambda key, value: number(key, value, error=TrialInputError, **kw)


def _confusion(key, value):
    """A 3x3 row-stochastic matrix (rows: true light/medium/heavy) as a tuple of tuples."""
    ok = isinstance(value, list | tuple) and len(value) == 3
    ok = ok and all(isinstance(r, list | tuple) and len(r) == 3 for r in value)
    if not ok:
        raise TrialInputError(
            f"{key} must be 3 rows of 3 numbers, got {shown(value)}; pass a 3x3 matrix"
        )
    rows = tuple(
        tuple(
            number(f"{key}[{i}][{j}]", v, ge=0.0, le=1.0, error=TrialInputError)
            for j, v in enumerate(r)
        )
        for i, r in enumerate(value)
    )
    for i, r in enumerate(rows):
        if abs(sum(r) - 1.0) > 1e-6:
            raise TrialInputError(
                f"{key} row {i} sums to {sum(r):g}, not 1; make each row a probability "
                "distribution over light, medium, heavy"
            )
    return rows


def _video_size(key, value):
    if not isinstance(value, list | tuple) or len(value) != 2:
        raise TrialInputError(
            f"{key} must be [width, height] in pixels, got {shown(value)}; pass e.g. [640, 480]"
        )
    w = number(f"{key} width", value[0], integer=True, ge=64, le=1280, error=TrialInputError)
    h = number(f"{key} height", value[1], integer=True, ge=48, le=960, error=TrialInputError)
    if w % 2 or h % 2:
        raise TrialInputError(f"{key} must be even sizes, got {w}x{h}; pass e.g. [640, 480]")
    return (w, h)


def _law(key, value):
    if not isinstance(value, LawParams):
        raise TrialInputError(
            f"{key} must be a LawParams, got {shown(value)}; set the gains in a [law] section"
        )
    return value


def _faults(key, value):
    if not isinstance(value, list | tuple) or not all(isinstance(f, FaultSpec) for f in value):
        raise TrialInputError(
            f"{key} must be FaultSpec entries, got {shown(value)}; "
            "declare faults as [[faults]] tables"
        )
    return tuple(value)


def _bool(key, value):
    return boolean(key, value, error=TrialInputError)


def _controller(key, value):
    from exolift.controllers.interface import check_spec

    if value is None:
        return None
    try:
        return check_spec(value)
    except ExoliftError as exc:
        raise TrialInputError(f"{key}: {exc}") from None


def _kwargs(key, value):
    if not isinstance(value, dict) or not all(isinstance(k, str) and k for k in value):
        raise TrialInputError(
            f"{key} must be a table of keyword arguments, got {shown(value)}; "
            "write them as key = value lines under [controller]"
        )
    bad = [k for k in value if not k.isidentifier()]
    if bad:
        raise TrialInputError(
            f"{key}: {bad[0]!r} is not a keyword argument name; use a Python identifier"
        )
    return dict(value)


def controller_tables(table: dict, source) -> tuple[dict, dict[str, dict]]:
    """A ``[controller]`` table -> (keyword arguments of the one controller, keyword arguments
    per controller ``[controller."package.module:Factory"]``)."""
    from exolift.controllers.interface import check_spec

    plain, per = {}, {}
    for k, v in table.items():
        if ":" in k:
            try:
                check_spec(k)
            except ExoliftError as exc:
                raise TrialError(f"{source}: [controller.{k!r}]: {exc}") from None
            if not isinstance(v, dict):
                raise TrialError(
                    f"{source}: [controller] {k!r} = {shown(v)} must be a table of its "
                    f'keyword arguments; write [controller."{k}"]'
                )
            per[k] = _kwargs(f"[controller.{k!r}]", v)
        else:
            plain[k] = v
    return _kwargs("[controller]", plain), per


def kwargs_for(spec: str | None, plain: dict, per: dict[str, dict]) -> dict:
    """The keyword arguments of controller ``spec``: its own sub-table if the config has one,
    else the plain ``[controller]`` keys."""
    if spec is not None and spec in per:
        return dict(per[spec])
    return dict(plain)


#: TrialOptions field -> check (type, finiteness, range; the reason for each upper bound).
_OPTION_RULES = {
    "perception": lambda k, v: choice(
        k, v, PERCEPTION_MODES, what="perception", error=TrialInputError
    ),
    "perception_latency_s": _num(ge=0.0, le=5.0, why="s; a lift takes about 2 s"),
    "perception_jitter_s": _num(ge=0.0, le=5.0, why="s; a lift takes about 2 s"),
    "perception_dropout": _num(ge=0.0, le=1.0, why="a probability"),
    "perception_head": lambda k, v: choice(
        k, v, CLASSIFIER_HEADS, what="classifier head", error=TrialInputError
    ),
    "perception_detector": lambda k, v: choice(
        k, v, tuple(DETECTOR_HEADS), what="detector head", error=TrialInputError
    ),
    "perception_opacity_gate": _bool,
    "confusion_matrix": _confusion,
    "ablations": lambda k, v: string_list(k, v, ABLATIONS, error=TrialInputError),
    "drive": lambda k, v: choice(
        k, v, ("controller", "prescribed"), what="drive", error=TrialInputError
    ),
    "prescribed_peak_nm": _num(ge=0.0, le=200.0, why="Nm, above the actuator's peak torque"),
    "law": _law,
    "imu_noise": _bool,
    "faults": _faults,
    "video": _bool,
    "rerun": _bool,
    "video_fps": _num(ge=1.0, le=240.0, why="frames per second the video writer takes"),
    "video_size": _video_size,
    "controller": _controller,
    "controller_kwargs": _kwargs,
}


#: Keys of the ``[trial]`` section that set :class:`TrialSpec` fields, not options.
SPEC_TRIAL_KEYS = ("physics_dt_s", "log_hz", "held_out_boxes", "human_control_hz")


@dataclass(frozen=True)
class TrialConfig:
    """A ``--config`` file: the options, and the :class:`TrialSpec` fields it sets."""

    options: TrialOptions = field(default_factory=TrialOptions)
    #: TrialSpec field -> value (``motion`` from ``[motion]``, the rates and boxes from ``[trial]``)
    spec: dict = field(default_factory=dict)
    #: ``[controller."package.module:Factory"]`` sub-tables: keyword arguments per controller
    controllers: dict = field(default_factory=dict)


def read_toml(path: Path, error: type[Exception]) -> dict:
    """The tables of a ``--config`` file; a missing file or bad TOML raise ``error`` (one line
    naming the file and the fix)."""
    if not path.is_file():
        raise error(f"config file {path} does not exist; pass an existing --config FILE.toml")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise error(f"config file {path} is not valid TOML ({exc}); fix its syntax") from None


def load_config(path: str | Path, base: TrialOptions | None = None) -> TrialConfig:
    """A TOML file's options and spec settings (unknown sections or keys name themselves).

    Sections ``[motion]`` (:class:`MotionParams`), ``[law]`` (:class:`LawParams`), ``[imu]``
    (``noise``), ``[perception]`` (``mode``, ``latency_s``, ``jitter_s``, ``dropout``,
    ``head``, ``detector``) and
    ``[trial]`` (the fields of :class:`TrialOptions` and :data:`SPEC_TRIAL_KEYS`),
    ``[controller]`` (keyword arguments of ``--controller``'s factory; or one
    ``[controller."package.module:Factory"]`` sub-table per controller).
    """
    path = Path(path)
    raw = read_toml(path, TrialError)
    opts = base or TrialOptions()
    known = {f.name for f in fields(TrialOptions)}
    changes: dict = {}
    spec: dict = {}
    per_controller: dict = {}
    for section, table in raw.items():
        if section != "faults" and not isinstance(table, dict):
            raise TrialError(
                f"{path}: {section} = {shown(table)} is not a [{section}] table; "
                "put its keys under a [section] header"
            )
        if section == "motion":
            spec["motion"] = _replace_checked(MotionParams(), table, "motion", path)
        elif section == "faults":
            changes["faults"] = parse_faults(table, source=str(path))
        elif section == "law":
            changes["law"] = _replace_checked(opts.law, table, "law", path)
        elif section == "controller":
            plain, per_controller = controller_tables(table, path)
            changes["controller_kwargs"] = kwargs_for(opts.controller, plain, per_controller)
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
                    with _naming(path, section, k):
                        spec[key] = _SPEC_KEY_RULES[key](key, v)
                    continue
                if key not in known or (section == "trial" and key in _NOT_IN_TRIAL):
                    raise TrialError(f"{path}: unknown key {k!r} in [{section}]")
                if section != "trial" and key not in _SECTION_KEYS[section]:
                    raise TrialError(f"{path}: unknown key {k!r} in [{section}]")
                with _naming(path, section, k):
                    changes[key] = _OPTION_RULES[key](key, v)
        else:
            raise TrialError(
                f"{path}: unknown section [{section}]; "
                "use motion, law, imu, perception, trial, controller or [[faults]]"
            )
    with _naming(path, "trial", None):
        options = replace(opts, **changes)
    if len(spec) > ("motion" in spec):
        # the rates' consistency (physics step vs the log and human control rates)
        with _naming(path, "trial", None):
            TrialSpec(**{k: v for k, v in spec.items() if k != "motion"})
    return TrialConfig(options=options, spec=spec, controllers=per_controller)


#: ``[perception]`` and ``[imu]`` keys (as TrialOptions fields); ``[trial]`` takes the others.
_SECTION_KEYS = {
    "perception": (
        "perception",
        "perception_latency_s",
        "perception_jitter_s",
        "perception_dropout",
        "perception_head",
        "perception_detector",
        "perception_opacity_gate",
    ),
    "imu": ("imu_noise",),
}
#: TrialOptions fields that a ``[trial]`` table cannot set (they have their own sections).
_NOT_IN_TRIAL = ("law", "faults", "controller", "controller_kwargs")


_SPEC_KEY_RULES = {k: _SPEC_RULES[k] for k in SPEC_TRIAL_KEYS}


class _naming:
    """Re-raise an :class:`ExoliftError` with the file, ``[section]`` and key in front."""

    def __init__(self, path: Path, section: str, key: str | None) -> None:
        self.path, self.section, self.key = path, section, key

    def __enter__(self):
        return self

    def __exit__(self, tp, exc, tb) -> bool:
        if exc is None or not isinstance(exc, ExoliftError):
            return False
        msg = str(exc)
        where = f"{self.path}: [{self.section}] "
        if self.key is not None and not msg.startswith(self.key):
            where += f"{self.key}: "
        raise _same_kind(exc, where + msg) from exc


def _same_kind(exc: ExoliftError, msg: str) -> ExoliftError:
    try:
        return type(exc)(msg)
    except Exception:  # noqa: BLE001 - an error class with another signature
        return TrialInputError(msg)


def _replace_checked(obj, table: dict, section: str, path: Path):
    names = {f.name for f in fields(obj)}
    for k in table:
        if k not in names:
            raise TrialError(
                f"{path}: unknown key {k!r} in [{section}]; known: {', '.join(sorted(names))}"
            )
    rules = _LAW_RULES if isinstance(obj, LawParams) else _MOTION_RULES
    for k, v in table.items():
        if k in rules:
            with _naming(path, section, k):
                rules[k](k, v)
    with _naming(path, section, None):
        return replace(obj, **table)
