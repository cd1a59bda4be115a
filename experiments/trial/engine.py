"""One closed-loop trial: the virtual subject tracks a scripted motion with its joint actuators.

:class:`Trial` is the loop; its parts can be read and tested alone:

- :mod:`.scenario` (:class:`~.scenario.Scenario`): the reference, the boxes, the compiled model
  and its addresses, the initial state and the floor-sink calibration;
- :mod:`.human_drive` (:class:`~.human_drive.HumanDrive`): the human's computed torque, the
  ground reaction split over the planted feet, the followers' (exoskeleton, held box)
  dynamics, the residual on the free root;
- :mod:`.events` (:class:`~.events.EventScript`): boxes set out, grasped and released;
- :mod:`.recorder` (:class:`~.recorder.Recorder`): the per-tick log and the residual's sums;
- :mod:`.guards` (:class:`~.guards.Guards`): the divergence checks.

The exoskeleton is driven by an :class:`ExoDrive`: none (``no_exo``), a prescribed hip torque
through the ideal torque sources, or the controller cascade (controllers/).

Divergence (non-finite state, energy blow-up, a body through the floor, tracking lost) stops the
trial with :class:`exolift.errors.DivergenceError` naming the time and the cause.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import mujoco
import numpy as np

from exolift.experiments.trial.drives import ExoDrive, NoDrive
from exolift.experiments.trial.events import EventScript
from exolift.experiments.trial.guards import Guards
from exolift.experiments.trial.human_drive import HumanDrive
from exolift.experiments.trial.recorder import LOG_COLUMNS, Recorder
from exolift.experiments.trial.scenario import (  # noqa: F401  (re-exported for callers)
    GRAVITY,
    MOMENT_JOINTS,
    SOLE_MOMENT_ARM_M,
    Scenario,
)
from exolift.experiments.trial.spec import TrialError, TrialSpec
from exolift.sim.motion import Reference

#: The observer hooks :class:`Trial` calls (see its docstring).
HOOKS = ("before_step", "after_step", "before_control", "after_control")

_BADQACC = int(mujoco.mjtWarning.mjWARN_BADQACC)  # a plain int: cheaper as an index


@dataclass
class TrialResult:
    """What a finished trial produced (before static optimisation and EMG)."""

    spec: TrialSpec
    log: dict[str, np.ndarray]
    reference: Reference
    boxes: list[dict]
    grasp_log: list[dict]
    residual: dict
    tracking_rmse_rad: float
    wall_s: float
    steps: int
    drive: ExoDrive
    qpos: np.ndarray  # (n_log, nq) full state at the log ticks, for static optimisation
    qvel: np.ndarray
    qacc: np.ndarray  # (n_log, nv) the accelerations the physics produced at those ticks
    model: mujoco.MjModel  # the scene with the muscles (the physics model has none), same qpos
    joint_torques: dict  # joint -> (n_log,) torque of the human's joint actuators (Nm)
    sink_m: tuple

    @property
    def realtime_factor(self) -> float:
        return self.steps * self.spec.physics_dt_s / self.wall_s


class Trial:
    """Build the scene and reference of a :class:`TrialSpec` and run it.

    Use :meth:`run`, or :meth:`start`, then :meth:`step` until :attr:`done`, then
    :meth:`finish`. A trial can be started again (a new run on the same scene).

    Args:
        spec: what the trial runs.
        drive: what drives the exoskeleton (default :class:`NoDrive`; settable until
            :meth:`start` as :attr:`drive`).
        observers: objects with any of the hooks below (see :meth:`add_observer`).
        record: keep the per-tick log (``False``: no log rows; :meth:`finish` then returns
            empty logs, but the loop and its numbers are the same).

    Hooks (dm_control style): an observer may define any of

    * ``before_step(trial)``: at the start of every :meth:`step` (before the step's events,
      ``trial.k`` is the step about to run, ``trial.time_s`` its time);
    * ``after_step(trial)``: at the end of every :meth:`step` that completed (after the
      physics, the log row and the divergence checks; ``trial.k`` already counts the step).
      A step that raised :class:`~exolift.errors.DivergenceError` calls no ``after_step``;
    * ``before_control(trial, t)`` / ``after_control(trial, t)``: just before and after the
      exoskeleton drive's ``control(t)``, once per physics step, between ``mj_step1`` and the
      human's computed torque; also in :meth:`start`'s pre-roll (``t = 0``). Controls written
      in ``after_control`` are the ones the physics step applies.

    Hooks are called in the order the observers were added; with none the loop is the bare one.
    The hooks' own time is not counted in the trial's ``wall_s``.

    Attributes: ``spec``, ``drive``, ``rng``, ``scene`` (:class:`Scenario`), ``human``
    (:class:`HumanDrive`), ``guards`` (:class:`Guards`), and after :meth:`start` ``events``
    (:class:`EventScript`), ``recorder`` (:class:`Recorder`), ``k`` (physics steps done),
    ``n_steps``, ``n_log``, ``steps_per_log``, ``sink_m``; ``model``, ``data``,
    ``reference``, ``placements`` and ``box_info`` are the scene's; ``just_released`` is True
    during the drive's control of a step whose events released a box.
    """

    LOG_COLUMNS = LOG_COLUMNS

    def __init__(
        self,
        spec: TrialSpec,
        drive: ExoDrive | None = None,
        *,
        observers=(),
        record: bool = True,
    ) -> None:
        self.spec = spec
        self.rng = np.random.default_rng(spec.seed)
        self.drive = drive if drive is not None else NoDrive()
        if not spec.exo and not isinstance(self.drive, NoDrive):
            raise TrialError("the no_exo condition takes no exoskeleton drive")
        self.just_released = False
        self.record = bool(record)
        self.scene = Scenario(spec, self.rng)
        self.model, self.data = self.scene.model, self.scene.data
        self.reference = self.scene.reference
        self.placements = self.scene.placements
        self.box_info = self.scene.box_info
        self.human = HumanDrive(self.scene, spec)
        self.guards = Guards(self.scene)
        self._observers: list = []
        self._hooks: dict[str, list] = {name: [] for name in HOOKS}
        for obs in observers:
            self.add_observer(obs)

    # -- observers --------------------------------------------------------------------------
    def add_observer(self, observer) -> None:
        """Call ``observer``'s hooks (any of :data:`HOOKS`) from now on."""
        self._observers.append(observer)
        self._rebind_hooks()

    def remove_observer(self, observer) -> None:
        self._observers.remove(observer)
        self._rebind_hooks()

    @property
    def observers(self) -> tuple:
        return tuple(self._observers)

    def _rebind_hooks(self) -> None:
        for name in HOOKS:
            self._hooks[name][:] = [
                getattr(o, name) for o in self._observers if callable(getattr(o, name, None))
            ]

    # -- the scene's addresses and measurements ---------------------------------------------
    @property
    def joints(self) -> list[str]:
        return self.scene.joints

    @property
    def moment_v(self) -> dict:
        return self.scene.moment_v

    @property
    def coupling_eq(self) -> list[int]:
        return self.scene.coupling_eq

    @property
    def human_v(self) -> np.ndarray:
        return self.scene.human_v

    @property
    def j_qadr(self) -> np.ndarray:
        return self.scene.j_qadr

    @property
    def j_vadr(self) -> np.ndarray:
        return self.scene.j_vadr

    def trunk_flexion(self) -> float:
        """True trunk flexion (rad): forward pitch of the thorax from vertical, in its heading."""
        return self.scene.trunk_flexion()

    def reference_error(self) -> np.ndarray:
        """Joint-angle error against the reference at the data's time (rad)."""
        return self.scene.reference_error()

    # -- the run's state --------------------------------------------------------------------
    @property
    def held(self) -> str | None:
        """The box in the hands (None: none)."""
        return self.events.held

    @property
    def grasp_log(self) -> list[dict]:
        return self.events.grasp_log

    @property
    def log(self) -> dict[str, np.ndarray]:
        return self.recorder.log

    @property
    def tau_log(self) -> np.ndarray:
        return self.recorder.tau_log

    @property
    def _li(self) -> int:
        return self.recorder.li

    @property
    def _qpos_log(self) -> np.ndarray:
        return self.recorder.qpos

    @property
    def _qvel_log(self) -> np.ndarray:
        return self.recorder.qvel

    @property
    def _qacc_log(self) -> np.ndarray:
        return self.recorder.qacc

    @property
    def time_s(self) -> float:
        return self.k * self.spec.physics_dt_s

    @property
    def done(self) -> bool:
        return self.k >= self.n_steps

    # -- the loop ---------------------------------------------------------------------------
    def run(self, *, preroll_s: float = 0.5, progress=None) -> TrialResult:
        """Run the whole trial: :meth:`start`, every physics step, :meth:`finish`."""
        self.start(preroll_s=preroll_s)
        n = self.n_steps
        while self.k < n:
            self.step()
            if progress is not None and self.k % 1000 == 0:
                progress(self.k / n)
        return self.finish()

    def start(self, *, preroll_s: float = 0.5, sink_m: tuple[float, float] | None = None) -> None:
        """Precompute the reference, settle the initial pose; then call :meth:`step`.

        ``sink_m``: the floor sink ``(depth m, growth m/kg)`` to use instead of calibrating it
        (e.g. the :attr:`sink_m` of an earlier run of this trial, which it reproduces).
        """
        spec = self.spec
        m, d = self.model, self.data
        dt = spec.physics_dt_s
        ref = self.reference
        self.n_steps = int(round(ref.duration_s / dt))
        self.steps_per_log = int(round(1.0 / (dt * spec.log_hz)))
        self.n_log = self.n_steps // self.steps_per_log if self.record else 0
        # the feet sink into the soft floor until it carries the subject: the reference pelvis
        # is lowered by that depth (with the box's weight when it is held)
        if sink_m is None:
            sink_m = self.scene.calibrate_sink()
        self.sink_m = tuple(sink_m)
        human = self.human
        human.prepare(self.n_steps, self.sink_m)
        self.scene.initial_state(z_offset=-self.sink_m[0])
        self.drive.bind(m, d, self)
        self.events = EventScript(self.scene)
        self.recorder = Recorder(self.scene, self.n_log)
        self.k = 0
        # events at time 0 (boxes set out, a box already in the hands) happen before the pre-roll
        mujoco.mj_kinematics(m, d)
        if self.events.play_due(0.0):
            self.just_released = True
        # pre-roll: hold the initial reference so that contacts and couplings settle
        for _ in range(int(round(preroll_s / dt))):
            mujoco.mj_step1(m, d)
            self._control_exo(0.0)
            human.control(0, self.events.held, False)
            mujoco.mj_step2(m, d)
            human.qacc_prev[:] = d.qacc
        d.time = 0.0
        self._check(0.0)
        self.k = 0
        self._wall = 0.0
        self._control_every = int(round(1.0 / (spec.human_control_hz * dt)))
        self._dt = dt
        # MjData's arrays of fixed size, looked up once (each attribute read builds a view)
        self._d_qacc, self._warnings = d.qacc, d.warning

    def _control_exo(self, t: float) -> None:
        hooks = self._hooks
        for hook in hooks["before_control"]:
            hook(self, t)
        self.drive.control(t)
        for hook in hooks["after_control"]:
            hook(self, t)

    def step(self) -> None:
        """One physics step of the closed loop (events, drive, human, log, divergence checks)."""
        hooks = self._hooks
        for hook in hooks["before_step"]:
            hook(self)
        t0 = time.perf_counter()
        m, d = self.model, self.data
        human, rec, events = self.human, self.recorder, self.events
        k = self.k
        t = k * self._dt
        if events.play_due(t):
            self.just_released = True
        walking = human._guide[k]
        if walking != human.feet_off:
            human.set_feet_contacts(not walking)
        mujoco.mj_step1(m, d)
        log_now = k % self.steps_per_log == 0 and rec.li < self.n_log
        self._control_exo(t)
        self.just_released = False
        if k % self._control_every == 0:
            human.control(k, events.held, False)
        else:  # between the human's updates the passive lumbar tissue still follows the angle
            human.apply_passive()
        if log_now:
            # the residual of the latest update of the human's control
            out = (human.residual, human.tracking_error(k))
            rec.accumulate(out)
            rec.log_state()
        mujoco.mj_step2(m, d)
        human.qacc_prev[:] = self._d_qacc
        if log_now:
            # after step2 the forces and constraint rows are those of the state at time t
            rec.log_tick(t, human.c[k], out, events.held, human.phases[k], self.drive)
        if k % 50 == 0 or self._warnings[_BADQACC].number:
            self._check(t)
        self.k += 1
        self._wall += time.perf_counter() - t0
        for hook in hooks["after_step"]:
            hook(self)

    def _check(self, t: float) -> None:
        """The divergence checks (:class:`Guards`) at time ``t``."""
        self.guards.check(t)

    def finish(self) -> TrialResult:
        """Collect the logs of a finished (or stopped) run."""
        spec = self.spec
        self._check(self.time_s)
        rec = self.recorder
        n = rec.li
        log = rec.logs()
        return TrialResult(
            spec=spec,
            log=log,
            reference=self.reference,
            boxes=self.box_info,
            grasp_log=self.events.grasp_log,
            residual=rec.residual(log, spec.subject.mass_kg),
            tracking_rmse_rad=rec.tracking_rmse(),
            wall_s=self._wall,
            steps=self.k,
            drive=self.drive,
            qpos=rec.qpos[:n],
            qvel=rec.qvel[:n],
            qacc=rec.qacc[:n],
            model=self.scene.muscle_model,
            joint_torques={j: rec.tau_log[:n, i].copy() for i, j in enumerate(self.joints)},
            sink_m=self.sink_m,
        )
