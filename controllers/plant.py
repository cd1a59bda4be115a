"""The D-SEA's rotor and spring as an exact 1-DOF plant: the multi-rate SEA loop (issue 15).

With the physics at 2 ms the 1 kHz SEA loop (PID + DOB) is sub-stepped: the rotor and the spring
leave MuJoCo's dynamics (:meth:`SeaPlant.take_over`) and are integrated here at the loop's rate
against the hip motion the physics provides; the hips get the spring's torque, its mean over the
physics step (so its impulse is the sub-steps'), through the ideal hip torque actuators
(``exo/ideal_hip_l/r``, half each, as the ``sea`` ablation drives them).

The model is MuJoCo's own for these dofs (output side, the ``motor`` joint's coordinates; the
rotor reflected through the gear as armature, sim/exo.py): with the spring deflection
``e = q_m - q_h`` (``q_h`` the mean of the two hip angles, the fixed tendon ``sea``)::

    J q_m'' = tau_in - K e - b e' - c q_m'          (c: the motor joint's own damping, 0)
    hips (both together):  tau_s = K e + b e'

``tau_in`` (the motor's ``Kt N i`` plus the friction and cogging torque) is held over a sub-step,
as the physics holds ``ctrl`` and ``qfrc_applied`` over its step; the hips move with the
velocity the physics has at the step's start (the angle extrapolated linearly across the
sub-steps: the issue measured ~0.01 Nm of spring-torque error for that, ~1 Nm holding the angle
constant). Over a sub-step of length ``h`` the deflection then obeys the linear ODE
``J e'' + (b + c) e' + K e = tau_in - c v_h``, integrated exactly by its matrix exponential
(zero-order hold), its spring impulse ``int tau_s = K int e + b (e1 - e0)`` with it: no
integrator error at any ``h`` (MuJoCo's semi-implicit step has a phase error of
~(w0 h)^2 / 24 = 2.4e-4 at 1 ms).

One source of truth: :meth:`SeaPlant.from_model` reads ``J`` (the motor dof's armature,
``ROTOR_INERTIA_KG_M2 * GEAR_RATIO**2``, plus the rotor body's inertia about the axis), ``K`` and
``b`` (the ``sea`` tendon's stiffness and damping, ``ExoConfig``), ``c`` and the actuator's gear
(``MOTOR_TORQUE_CONSTANT_NM_A * GEAR_RATIO``) and current range from the compiled model, i.e.
what sim/exo.py wrote into the MJCF.
"""

from __future__ import annotations

import math

import numpy as np

from exolift.errors import InvalidInputError


class SeaPlant:
    """The rotor + spring, exactly discretised at the SEA loop's period ``dt_s``.

    Args:
        inertia_kg_m2: ``J``, the rotor's inertia at the output (Nm s^2/rad).
        stiffness_nm_rad: ``K``; damping_nms_rad: ``b`` (the spring's).
        dt_s: the sub-step (the SEA loop's period).
        rotor_damping_nms_rad: ``c``, the motor joint's damping relative to the back frame.
        gear_nm_a: torque per ampere at the output (``Kt N``); max_current_a: the actuator's
            control range (MuJoCo clamps ``ctrl`` to it).
    """

    def __init__(
        self,
        inertia_kg_m2: float,
        stiffness_nm_rad: float,
        damping_nms_rad: float,
        dt_s: float,
        *,
        rotor_damping_nms_rad: float = 0.0,
        gear_nm_a: float = 1.0,
        max_current_a: float = math.inf,
    ) -> None:
        for key, v, low in (
            ("inertia_kg_m2", inertia_kg_m2, 0.0),
            ("stiffness_nm_rad", stiffness_nm_rad, 0.0),
            ("dt_s", dt_s, 0.0),
        ):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > low):
                raise InvalidInputError(f"SeaPlant {key}={v!r} must be a positive number")
        for key, v in (
            ("damping_nms_rad", damping_nms_rad),
            ("rotor_damping_nms_rad", rotor_damping_nms_rad),
        ):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InvalidInputError(f"SeaPlant {key}={v!r} must be a number >= 0")
        self.J, self.K = float(inertia_kg_m2), float(stiffness_nm_rad)
        self.b = float(damping_nms_rad)
        self.c, self.h = float(rotor_damping_nms_rad), float(dt_s)
        self.gear, self.imax = float(gear_nm_a), float(max_current_a)
        self._discretise()
        self.model = None
        self.q = self.w = 0.0
        self.begin(0.0, 0.0)

    def _discretise(self) -> None:
        """``expm`` of the augmented system ``[e, e', u, int e]`` over one sub-step."""
        from scipy.linalg import expm

        J, K, b, c = self.J, self.K, self.b, self.c
        f = np.zeros((4, 4))
        f[0, 1] = 1.0
        f[1, 0], f[1, 1], f[1, 2] = -K / J, -(b + c) / J, 1.0 / J
        f[3, 0] = 1.0
        e = expm(f * self.h)
        # (plain floats: the sub-step is scalar arithmetic, no array per step)
        self._p = tuple(float(x) for x in (e[0, 0], e[0, 1], e[0, 2]))
        self._v = tuple(float(x) for x in (e[1, 0], e[1, 1], e[1, 2]))
        self._y = tuple(float(x) for x in (e[3, 0], e[3, 1], e[3, 2]))

    @property
    def natural_frequency_rad_s(self) -> float:
        """``sqrt(K / J)``: the rotor's free oscillation on the spring, hips held."""
        return math.sqrt(self.K / self.J)

    # -- MuJoCo ------------------------------------------------------------------------------
    @classmethod
    def from_model(cls, model, dt_s: float, *, prefix: str = "exo/") -> SeaPlant:
        """The plant of ``model``'s D-SEA (joint ``motor``, tendon ``sea``, actuator ``motor``),
        from the values the compiled model holds (sim/exo.py's constants), before
        :meth:`take_over`."""
        j = model.joint(prefix + "motor")
        jid, dof = int(j.id), int(j.dofadr[0])
        ten = model.tendon(prefix + "sea").id
        act = model.actuator(prefix + "motor").id
        k = float(model.tendon_stiffness[ten])
        if k <= 0.0:
            raise InvalidInputError(
                f"tendon {prefix}sea has stiffness {k:g}: the model's SEA was taken over "
                "already; build the plant from a fresh copy of the model"
            )
        if float(model.dof_frictionloss[dof]) != 0.0 or np.any(model.tendon_lengthspring[ten]):
            raise InvalidInputError(
                f"joint {prefix}motor has frictionloss or tendon {prefix}sea a spring length: "
                "the plant models neither; set both to 0"
            )
        # the rotor body's inertia about the joint axis (a leaf body: MuJoCo's M[dof, dof])
        body = int(model.jnt_bodyid[jid])
        axis = np.asarray(model.jnt_axis[jid], float)
        rot = np.zeros(9)
        import mujoco

        mujoco.mju_quat2Mat(rot, model.body_iquat[body])
        r_axis = rot.reshape(3, 3).T @ axis  # the axis in the inertia's principal frame
        arm = np.asarray(model.body_ipos[body], float) - np.asarray(model.jnt_pos[jid], float)
        perp2 = float(arm @ arm - (arm @ axis) ** 2)
        inertia = float(model.body_inertia[body] @ r_axis**2) + float(model.body_mass[body]) * perp2
        ctrl = model.actuator_ctrlrange[act]
        plant = cls(
            float(model.dof_armature[dof]) + inertia,
            k,
            float(model.tendon_damping[ten]),
            dt_s,
            rotor_damping_nms_rad=float(model.dof_damping[dof]),
            gear_nm_a=float(model.actuator_gear[act, 0]),
            max_current_a=float(max(abs(ctrl[0]), abs(ctrl[1])))
            if model.actuator_ctrllimited[act]
            else math.inf,
        )
        plant._bind(model, prefix, ten, dof, int(j.qposadr[0]))
        return plant

    def _bind(self, model, prefix, ten, dof, qadr) -> None:
        self.model, self._ten, self._dof, self._qadr = model, ten, dof, qadr
        hips = [model.joint(prefix + f"hip_{s}") for s in ("l", "r")]
        self._hq = tuple(int(h.qposadr[0]) for h in hips)
        self._hv = tuple(int(h.dofadr[0]) for h in hips)

    def take_over(self) -> None:
        """Take the rotor out of MuJoCo's dynamics: the ``sea`` tendon's stiffness and damping
        are set to 0 in the bound model, so the spring acts only here; the ``motor`` dof stays
        compiled (an idle joint: the trial's qpos layout, logs and the muscled twin model are
        unchanged) and its actuator and applied force are left at 0 by the controller."""
        m = self.model
        m.tendon_stiffness[self._ten] = 0.0
        m.tendon_damping[self._ten] = 0.0

    def reset_from(self, data) -> None:
        """The rotor where the physics has it (its initial state)."""
        self.q = float(data.qpos[self._qadr])
        self.w = float(data.qvel[self._dof])

    def hips(self, data) -> tuple[float, float]:
        """The mean hip angle and velocity of the physics (rad, rad/s)."""
        (ql, qr), (vl, vr) = self._hq, self._hv
        qpos, qvel = data.qpos, data.qvel
        return 0.5 * (qpos[ql].item() + qpos[qr].item()), 0.5 * (qvel[vl].item() + qvel[vr].item())

    # -- stepping ----------------------------------------------------------------------------
    def begin(self, q_hip: float, v_hip: float) -> None:
        """Start a physics step: the hips at ``q_hip`` moving at ``v_hip`` (held over it)."""
        self.q_hip, self.v_hip = q_hip, v_hip
        self.impulse = 0.0
        self.n = 0

    def deflection(self) -> float:
        """The spring deflection now (rad): rotor less the extrapolated hip angle."""
        return self.q - (self.q_hip + self.v_hip * (self.n * self.h))

    def spring_torque(self) -> float:
        """``K e + b e'`` now (Nm, both hips together)."""
        return self.K * self.deflection() + self.b * (self.w - self.v_hip)

    def substep(self, current_a: float, passive_nm: float = 0.0) -> None:
        """One sub-step with the winding's ``current_a`` (clamped to the actuator's range) and
        ``passive_nm`` (friction and cogging, Nm at the output) held over it."""
        i = min(max(current_a, -self.imax), self.imax)
        u = i * self.gear + passive_nm - self.c * self.v_hip
        h = self.h
        ql = self.q_hip + self.v_hip * (self.n * h)
        e, ed = self.q - ql, self.w - self.v_hip
        p0, p1, p2 = self._p
        v0, v1, v2 = self._v
        y0, y1, y2 = self._y
        e1 = p0 * e + p1 * ed + p2 * u
        ed1 = v0 * e + v1 * ed + v2 * u
        self.impulse += self.K * (y0 * e + y1 * ed + y2 * u) + self.b * (e1 - e)
        self.n += 1
        self.q = e1 + ql + self.v_hip * h
        self.w = ed1 + self.v_hip

    def mean_torque(self) -> float:
        """The spring's mean torque over the sub-steps since :meth:`begin` (Nm, both hips)."""
        return self.impulse / (self.n * self.h) if self.n else self.spring_torque()
