"""The controller interface: one typed protocol per level of the cascade.

Every level is a :class:`typing.Protocol` (``runtime_checkable``), so a controller needs no
exolift base class, only the methods. Each level has its own method name, so the level of an
object is recognised from what it has (:func:`controller_level`). Signals are SI, torques are
hip extension positive and for both hips together (half each), angles are trunk flexion from
vertical (forward positive; ``dtheta > 0`` while lowering, the paper's convention).

======================  ==========  =========================================================
level                   rate        in -> out
======================  ==========  =========================================================
:class:`AssistanceLaw`  ``mid_hz``  trunk estimates (rad, rad/s, rad/s^2) -> torque command Nm
:class:`PayloadPolicy`  ``mid_hz``  payload class (-1 none, 0 light, 1 medium, 2 heavy) -> k_pyl
:class:`TorqueLoop`     ``sea_hz``  torque reference, spring torque Nm, motor speed rad/s -> A
:class:`CascadeController` ``sea_hz`` :class:`Observation` -> torque reference Nm
======================  ==========  =========================================================

Default rates (:class:`exolift.controllers.rates.Rates`): ``sea_hz`` 1000, ``mid_hz`` 100.

Whatever the level, :class:`exolift.controllers.cascade.ExoController` keeps its safety layer
between the user's output and the motor: the watchdog's assistance scale, the +-30 Nm and
+-300 Nm/s limits of the torque reference, the monitors (over-torque, runaway, sensors) and
the motor's current, power and speed limits (``MotorModel.limit``) on any current. None of it
can be switched off from a controller.

:func:`load_controller` builds a controller from ``package.module:Factory`` (an import path,
nothing executed from data files) and checks it against the protocols at the door.
"""

from __future__ import annotations

import importlib
import inspect
import os
import re
import sys
from typing import Protocol, runtime_checkable

from exolift.errors import ExoliftError, InvalidInputError


class ControllerError(InvalidInputError):
    """A ``--controller`` that cannot be loaded or does not satisfy the interface."""


#: Keys of ``summary.json``'s ``controller`` that a user controller's own parameters may not take:
#: those exolift writes whatever the level, and those of the paper's parts it keeps beside a
#: user's (the payload gains and policy, the SEA loop's PID and DOB, the estimator's constants),
#: which a user's key of the same name would otherwise silently replace.
RESERVED_PARAMETERS = frozenset(
    {"name", "level", "safety", "rates_hz", "ablations", "motor", "imu", "output", "calibration"}
    | {"k_pyl", "payload_policy", "pid", "dob", "complementary_alpha", "derivative_tau_s"}
)


def reserved_parameters(level: str | None = None) -> frozenset:
    """:data:`RESERVED_PARAMETERS`, and for a user ``policy`` or ``torque_loop`` (which run
    under the paper's law) the paper's law parameters too (``LawParams``' fields), which
    ``summary.json``'s ``controller`` then lists beside the user's."""
    if level not in ("policy", "torque_loop"):
        return RESERVED_PARAMETERS
    import dataclasses

    from exolift.controllers.law import LawParams  # (law.py imports this module)

    return RESERVED_PARAMETERS | {f.name for f in dataclasses.fields(LawParams)}


def checked_parameters(name: str, obj, level: str | None = None) -> dict:
    """``obj``'s :func:`controller_parameters`, refused when one of them would overwrite
    exolift's own keys (:func:`reserved_parameters` of the controller's ``level``)."""
    own = controller_parameters(obj)
    bad = sorted(reserved_parameters(level) & set(own))
    if bad:
        raise ControllerError(
            f"controller {name}: parameter name(s) {', '.join(bad)} are exolift's own in "
            "summary.json; rename them"
        )
    return own


def check_ablations(level: str, ablations) -> None:
    """Ablations aimed at a part the user controller of ``level`` replaces are refused."""
    abl = set(ablations)
    if level == "law" and "velocity_term" in abl:
        raise ControllerError(
            "the velocity_term ablation applies to the paper's law, not a user law; drop it"
        )
    if level == "torque_loop" and abl & {"dob", "sea"}:
        raise ControllerError(
            "the dob and sea ablations replace the SEA loop, which a user torque loop already "
            "does; drop them"
        )


@runtime_checkable
class AssistanceLaw(Protocol):
    """Mid-level assistance law, called once per mid-level tick (``mid_hz``, default 100 Hz).

    In: the trunk estimator's flexion ``theta_rad`` (rad), its rate ``dtheta_rad_s`` (rad/s,
    > 0 lowering) and the filtered derivative ``ddtheta_rad_s2`` (rad/s^2). Out: the hip
    torque command ``tau_cmd`` (Nm, extension positive, both hips together), before the
    payload gain ``k_pyl`` and the safety layer.
    """

    def assistance_torque_nm(
        self, theta_rad: float, dtheta_rad_s: float, ddtheta_rad_s2: float
    ) -> float: ...

    def parameters(self) -> dict:
        """The parameters in force (JSON-serialisable), for ``summary.json``'s ``controller``."""
        ...

    def reset(self) -> None:
        """Back to the initial state (called before every trial and calibration lift)."""
        ...


@runtime_checkable
class PayloadPolicy(Protocol):
    """Payload policy, called once per mid-level tick: the payload class reported by the
    perception (-1 none yet, 0 light, 1 medium, 2 heavy) -> the dimensionless gain ``k_pyl``
    (``tau_adj = k_pyl * tau_cmd``). :class:`exolift.controllers.law.StaticPolicy` and
    :class:`~exolift.controllers.law.AdaptivePolicy` are the paper's."""

    def gain(self, payload_class: int) -> float: ...


@runtime_checkable
class TorqueLoop(Protocol):
    """Low-level torque loop, called once per SEA tick (``sea_hz``, default 1 kHz).

    In: the (limited) torque reference ``tau_ref_nm`` (Nm), the spring torque as the SEA's
    encoder measures it ``tau_spring_nm`` (Nm, both hips) and the motor's speed at the gear
    output ``motor_speed_rad_s`` (rad/s, as its encoder reports it). Out: the motor current
    command (A; positive raises the spring torque), which the motor's limits then clip.
    ``reset(tau0_nm)``: at rest at spring torque ``tau0_nm`` (a bumpless restart after a hold
    or a cut, and before every trial with 0).
    """

    def motor_current_a(
        self, tau_ref_nm: float, tau_spring_nm: float, motor_speed_rad_s: float
    ) -> float: ...

    def reset(self, tau0_nm: float = 0.0) -> None: ...


@runtime_checkable
class CascadeController(Protocol):
    """A controller that does the whole cascade above the torque loop, called once per SEA
    tick (``sea_hz``): an :class:`Observation` of the sensors -> the hip torque reference
    (Nm, extension positive, both hips), which then passes the safety layer and the SEA loop.
    ``reset()`` before every trial."""

    def torque_reference_nm(self, obs: Observation) -> float: ...

    def reset(self) -> None: ...


class Observation:
    """What a :class:`CascadeController` sees at a SEA tick (one object, updated in place).

    Sensors: ``time_s`` (s), ``imu_gyro_rad_s`` and ``imu_accel_m_s2`` (3 each, the back
    plate's IMU after its noise model, last IMU sample), ``tau_spring_nm`` (Nm, measured; NaN
    while no encoder can be trusted), ``motor_speed_rad_s`` (rad/s). The cascade's own
    estimates and signals: ``theta_rad``, ``dtheta_rad_s``, ``ddtheta_rad_s2`` (the trunk
    estimator), ``tau_cmd_nm`` (the paper's law at ``k_pyl = 1``), ``tau_ref_nm`` (the limited
    reference of the previous tick), ``payload_class`` (-1 none, 0, 1, 2, from the
    perception). Trial context (set by the trial's drive; 0 outside a trial):
    ``time_fraction`` (elapsed fraction of the trial), ``cycle_fraction`` (progress through the
    current lift cycle, 0 outside one), ``phase`` (the reference motion's lift phase index,
    :data:`exolift.sim.motion.PHASES`).
    """

    __slots__ = (
        "time_s",
        "imu_gyro_rad_s",
        "imu_accel_m_s2",
        "tau_spring_nm",
        "motor_speed_rad_s",
        "theta_rad",
        "dtheta_rad_s",
        "ddtheta_rad_s2",
        "tau_cmd_nm",
        "tau_ref_nm",
        "payload_class",
        "time_fraction",
        "cycle_fraction",
        "phase",
    )

    def __init__(self) -> None:
        self.time_s = 0.0
        self.imu_gyro_rad_s = (0.0, 0.0, 0.0)
        self.imu_accel_m_s2 = (0.0, 0.0, 0.0)
        self.tau_spring_nm = 0.0
        self.motor_speed_rad_s = 0.0
        self.theta_rad = self.dtheta_rad_s = self.ddtheta_rad_s2 = 0.0
        self.tau_cmd_nm = self.tau_ref_nm = 0.0
        self.payload_class = -1
        self.time_fraction = self.cycle_fraction = 0.0
        self.phase = 0

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__slots__}


#: The protocols, highest level first (the order :func:`controller_level` tries them in).
LEVELS: dict[str, type] = {
    "cascade": CascadeController,
    "law": AssistanceLaw,
    "policy": PayloadPolicy,
    "torque_loop": TorqueLoop,
}
#: The members each protocol needs (for the messages).
_MEMBERS = {
    "cascade": ("torque_reference_nm", "reset"),
    "law": ("assistance_torque_nm", "parameters", "reset"),
    "policy": ("gain",),
    "torque_loop": ("motor_current_a", "reset"),
}


def controller_level(obj) -> str | None:
    """``"cascade"``, ``"law"``, ``"policy"`` or ``"torque_loop"``: the protocol ``obj``
    satisfies (None: none). An object satisfying several is refused (ambiguous level)."""
    if inspect.isclass(obj):
        return None  # a class is a factory, not a controller
    hits = [name for name, proto in LEVELS.items() if isinstance(obj, proto)]
    hits = [h for h in hits if all(callable(getattr(obj, m, None)) for m in _MEMBERS[h])]
    if len(hits) > 1:
        raise ControllerError(
            f"controller {type(obj).__name__} has the methods of several levels "
            f"({', '.join(hits)}); give it the methods of exactly one (docs/controllers.md)"
        )
    return hits[0] if hits else None


def missing_members(obj) -> str:
    """What ``obj`` lacks for the protocol it comes closest to (for a one-line error)."""
    best = None
    for name, members in _MEMBERS.items():
        have = [m for m in members if callable(getattr(obj, m, None))]
        lack = [m for m in members if m not in have]
        # the protocol's distinctive method counts most (its first member)
        score = (members[0] in have, len(have) / len(members))
        if best is None or score > best[0]:
            best = (score, name, lack)
    _, name, lack = best
    if not best[0][0] and not best[0][1]:
        return (
            "none of the controller methods: a law needs assistance_torque_nm(theta_rad, "
            "dtheta_rad_s, ddtheta_rad_s2), parameters() and reset(); a policy gain("
            "payload_class); a torque loop motor_current_a(tau_ref_nm, tau_spring_nm, "
            "motor_speed_rad_s) and reset(tau0_nm); a cascade torque_reference_nm(obs) and "
            "reset()"
        )
    return f"the {name} method(s) {', '.join(m + '()' for m in lack)}"


def controller_parameters(obj) -> dict:
    """The controller's ``parameters()`` (any level; ``{}`` without the method), checked to be
    a dict."""
    fn = getattr(obj, "parameters", None)
    if not callable(fn):
        fn = getattr(obj, "as_dict", None)
    if not callable(fn):
        return {}
    p = fn()
    if not isinstance(p, dict):
        raise ControllerError(
            f"controller {type(obj).__name__}.parameters() returned {type(p).__name__}, "
            "not a dict; return a dict of its parameters"
        )
    return p


_SPEC = re.compile(r"^[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*:[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*$")


def check_spec(spec: str) -> str:
    """``package.module:Factory`` (dotted names only), or a one-line error."""
    if not isinstance(spec, str) or not _SPEC.match(spec):
        raise ControllerError(
            f"--controller {spec!r} is not an import path; pass package.module:Factory "
            "(e.g. mylab.laws:EmgLaw, with mylab importable)"
        )
    return spec


def _import(mod_name: str):
    """Import ``mod_name``; a module in the current folder is found too (appended to the end
    of ``sys.path``, so it never shadows an installed package), as ``python -m`` would."""
    try:
        return importlib.import_module(mod_name)
    except ModuleNotFoundError as exc:
        top = mod_name.split(".")[0]
        cwd = os.getcwd()
        if exc.name != top or cwd in sys.path:
            raise
        sys.path.append(cwd)
        return importlib.import_module(mod_name)


def load_factory(spec: str):
    """The object that ``package.module:Factory`` names (imports the module)."""
    check_spec(spec)
    mod_name, attr = spec.split(":", 1)
    try:
        obj = _import(mod_name)
    except ImportError as exc:
        raise ControllerError(
            f"--controller {spec}: cannot import {mod_name} ({exc}); put its folder on "
            "PYTHONPATH or install it"
        ) from None
    except Exception as exc:  # noqa: BLE001 - the user's module failed while importing
        raise ControllerError(
            f"--controller {spec}: importing {mod_name} failed: {type(exc).__name__}: {exc}"
        ) from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ControllerError(
                f"--controller {spec}: {mod_name} has no attribute {attr!r}; name a class or "
                "function defined there"
            )
        obj = getattr(obj, part)
    return obj


def load_controller(spec: str, kwargs: dict | None = None):
    """``(controller, level)`` from ``package.module:Factory`` and its keyword arguments
    (the ``[controller]`` table). ``Factory`` is called with ``kwargs``; what it returns must
    satisfy one protocol, else a one-line :class:`ControllerError` names what is missing."""
    kwargs = dict(kwargs or {})
    factory = load_factory(spec)
    if not callable(factory):
        raise ControllerError(
            f"--controller {spec}: {type(factory).__name__} is not callable; name a class or "
            "a function that returns the controller"
        )
    try:
        obj = factory(**kwargs)
    except ExoliftError as exc:
        raise ControllerError(f"--controller {spec}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - the factory's own failure, as one line
        msg = str(exc).splitlines()[0] if str(exc) else ""
        raise ControllerError(
            f"--controller {spec}({', '.join(kwargs)}) failed: {type(exc).__name__}: {msg}; "
            "check the [controller] table of --config"
        ) from None
    level = controller_level(obj)
    if level is None:
        raise ControllerError(
            f"--controller {spec}: {type(obj).__name__} satisfies no controller protocol, it "
            f"lacks {missing_members(obj)} (docs/controllers.md, 'Bring your own controller')"
        )
    return obj, level
