"""A MuJoCo test bench for the SEA loop: the fitted exoskeleton with its belt fixed to the world,
no gravity, the back frame and abduction hinges held, and the hips driven by stiff position
servos (``hip_servo_l/r``, reference in rad) that impose the human's hip motion on the output
side. Optional unmodelled motor friction (``frictionloss``) and viscous damping on the ``motor``
joint. Used by the tests and the benchmark."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from exolift.sim.anthropometry import Subject
from exolift.sim.exo import ExoConfig, exo_spec


def sea_bench(
    *,
    subject: Subject | None = None,
    config: ExoConfig | None = None,
    motor_friction_nm: float = 0.0,
    motor_damping_nms: float = 0.0,
    hip_kp: float = 5000.0,
    hip_kv: float = 60.0,
    timestep: float = 0.001,
) -> mujoco.MjModel:
    subject = subject or Subject(1.76, 72.0, id="mean")
    spec = exo_spec(subject, config)
    spec.delete(spec.joint("belt_free"))
    spec.option.gravity = [0.0, 0.0, 0.0]
    spec.option.timestep = timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    for name in (
        "trunk_hinge",
        "abduction_l",
        "abduction_r",
        "back_slide",
        "cuff_slide_l",
        "cuff_slide_r",
    ):
        eq = spec.add_equality()
        eq.type = mujoco.mjtEq.mjEQ_JOINT
        eq.name = f"hold_{name}"
        eq.objtype = mujoco.mjtObj.mjOBJ_JOINT
        eq.name1 = name
        eq.solref = [0.005, 1.0]
    m = spec.joint("motor")
    m.frictionloss = motor_friction_nm
    m.damping = [motor_damping_nms, 0.0, 0.0]
    for side in ("l", "r"):
        a = spec.add_actuator()
        a.name = f"hip_servo_{side}"
        a.target = f"hip_{side}"
        a.trntype = mujoco.mjtTrn.mjTRN_JOINT
        a.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        a.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        a.gainprm[0] = hip_kp
        a.biasprm[:3] = [0.0, -hip_kp, -hip_kv]
        a.ctrlrange = [-3.0, 3.0]
    return spec.compile()


def lifting_hip_angle(t: float, *, period_s: float = 1.7, amplitude_rad: float = 1.2) -> float:
    """Mean hip angle (extension +) of a lift: from flexed (-amplitude) up to standing (0) over
    ``period_s`` (half-cosine), standing afterwards."""
    if t <= 0.0:
        return -amplitude_rad
    if t >= period_s:
        return 0.0
    return -amplitude_rad * 0.5 * (1.0 + math.cos(math.pi * t / period_s))


def half_sine(t: float, *, peak_nm: float = 25.0, period_s: float = 1.7) -> float:
    """The lifting-like torque profile: 0 -> peak -> 0 as a half sine over ``period_s``."""
    return peak_nm * math.sin(math.pi * t / period_s) if 0.0 <= t <= period_s else 0.0


class SeaRig:
    """Runs a :class:`controllers.sea.SeaController` on :func:`sea_bench` in closed loop."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.a_motor = model.actuator("motor").id
        self.a_hips = [model.actuator(f"hip_servo_{s}").id for s in ("l", "r")]
        self.s_defl = model.sensor_adr[model.sensor("sea_deflection").id]
        self.s_vel = model.sensor_adr[model.sensor("motor_velocity").id]
        self.k = float(np.ravel(model.tendon_stiffness)[model.tendon("sea").id])
        self.motor_dof = model.joint("motor").dofadr[0]
        self.motor_qpos = model.joint("motor").qposadr[0]
        self._q0 = 0.0

    def reset(self, hip0: float = 0.0) -> None:
        mujoco.mj_resetData(self.model, self.data)
        for name in ("hip_l", "hip_r"):
            self.data.qpos[self.model.joint(name).qposadr[0]] = hip0
        self.data.qpos[self.model.joint("motor").qposadr[0]] = hip0
        self._q0 = hip0
        self.data.ctrl[self.a_hips] = hip0
        mujoco.mj_forward(self.model, self.data)

    def run(self, controller, reference, *, duration_s: float, hip=None, disturbance=None):
        """Simulate; ``reference(t)`` Nm, ``hip(t)`` rad (mean hip angle), ``disturbance(t)``
        Nm applied to the motor joint. Returns arrays t, tau_ref, tau_s, current, w_hat."""
        m, d = self.model, self.data
        n = int(round(duration_s / m.opt.timestep))
        out = np.empty((n, 5))
        sd = d.sensordata
        for k in range(n):
            t = d.time
            if hip is not None:
                d.ctrl[self.a_hips[0]] = d.ctrl[self.a_hips[1]] = hip(t)
            if disturbance is not None:
                d.qfrc_applied[self.motor_dof] = disturbance(t)
            tau_s = self.k * sd[self.s_defl]
            r = reference(t)
            # the true gear-output angle (from the rest pose) for the actuator's cogging
            i = controller.step(r, tau_s, sd[self.s_vel], d.qpos[self.motor_qpos] - self._q0)
            d.ctrl[self.a_motor] = i
            out[k] = (t, r, tau_s, i, controller.w_hat)
            mujoco.mj_step(m, d)
        return out


def sine_gain(
    rig: SeaRig,
    controller,
    freq_hz: float,
    *,
    offset_nm: float = 5.0,
    amp_nm: float = 2.0,
    periods: int = 6,
    settle_s: float = 0.3,
) -> tuple[float, float]:
    """(gain, phase rad) from reference to spring torque at ``freq_hz``, hips held, by a
    least-squares sine fit over the last ``periods`` periods."""
    w = 2 * math.pi * freq_hz
    duration = settle_s + periods / freq_hz
    rig.reset()
    controller.reset()
    out = rig.run(controller, lambda t: offset_nm + amp_nm * math.sin(w * t), duration_s=duration)
    t, y = out[:, 0], out[:, 2]
    m = t >= duration - periods / freq_hz
    A = np.column_stack([np.sin(w * t[m]), np.cos(w * t[m]), np.ones(m.sum())])
    (s, c, _), *_ = np.linalg.lstsq(A, y[m], rcond=None)
    return math.hypot(s, c) / amp_nm, math.atan2(c, s)


def bandwidth_hz(
    rig: SeaRig, controller, *, f_lo: float = 1.0, f_hi: float = 150.0, n: int = 16
) -> tuple[float, list]:
    """-3 dB closed-loop bandwidth (Hz): the first frequency of a log sweep where the gain falls
    below 1/sqrt(2), interpolated in log frequency. Returns (bandwidth, [(f, gain, phase)])."""
    freqs = np.geomspace(f_lo, f_hi, n)
    rows = []
    for f in freqs:
        g, ph = sine_gain(rig, controller, float(f))
        rows.append((float(f), g, ph))
    lim = 1 / math.sqrt(2)
    for (f0, g0, _), (f1, g1, _) in zip(rows, rows[1:], strict=False):
        if g0 >= lim > g1:
            x = (g0 - lim) / (g0 - g1)
            return float(math.exp(math.log(f0) + x * (math.log(f1) - math.log(f0)))), rows
    return float("nan"), rows
