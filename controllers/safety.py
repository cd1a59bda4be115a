"""Safety layer: torque and torque-rate limits of the device, a sensor watchdog, a fault log.

* The assistance reference is clipped to ``+-max_torque_nm`` and its rate to
  ``+-max_torque_rate_nm_s`` (applied at the SEA rate, so the mid-level law's steps reach the
  SEA loop as ramps).
* The watchdog ramps assistance down linearly to zero over ``ramp_down_s`` as soon as a sensor
  is missing, non-finite or stale (its time stamp older than ``stale_timeout_s``); once every
  sensor has been good for ``recover_after_s`` it ramps back up over ``ramp_up_s``.
* Every fallback is one *episode* in :attr:`FaultLog.faults`:
  ``{"time_s", "kind": "limit" | "fallback" | "detection", "cause", "value", "end_time_s",
  "ticks"}`` (``end_time_s`` is ``None`` while it lasts), ready for ``summary.json``'s
  ``faults``. Routine limit clipping (kind ``limit``) is one record per cause with counts
  (``episodes``, ``ticks``; ``time_s`` the first hit, ``end_time_s`` the end of the last).
* The monitors (:class:`Monitors`) log each detection once per episode with ``monitor``,
  ``reaction`` and ``latency_s`` (from the injected fault's start; None without one).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from exolift.errors import InvalidInputError


@dataclass(frozen=True)
class SafetyLimits:
    """Device limits (Nm, Nm/s) and watchdog timing (s)."""

    max_torque_nm: float = 30.0
    max_torque_rate_nm_s: float = 300.0
    stale_timeout_s: float = 0.05
    ramp_down_s: float = 0.3
    ramp_up_s: float = 1.0
    recover_after_s: float = 0.2

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not (math.isfinite(value) and value > 0):
                raise InvalidInputError(f"SafetyLimits.{name}={value!r} must be a positive number")

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


class FaultLog:
    """Episodes of limit hits and fallbacks, one dict each (see module doc)."""

    def __init__(self) -> None:
        self.faults: list[dict] = []
        self._open: dict[str, dict] = {}
        self._limits: dict[str, dict] = {}

    def active(self, t: float, kind: str, cause: str, value: float | None = None) -> None:
        ep = self._open.get(cause)
        if ep is None:
            v = None if value is None or not math.isfinite(value) else float(value)
            agg = self._limits.get(cause) if kind == "limit" else None
            if agg is not None:  # routine clipping: one record per cause, with counts
                agg["episodes"] += 1
                agg["end_time_s"] = None
                ep = agg
            else:
                ep = {
                    "time_s": float(t),
                    "kind": kind,
                    "cause": cause,
                    "value": v,
                    "end_time_s": None,
                    "ticks": 0,
                }
                if kind == "limit":
                    ep["episodes"] = 1
                    self._limits[cause] = ep
                self.faults.append(ep)
            self._open[cause] = ep
        ep["ticks"] += 1

    def detect(
        self,
        t: float,
        monitor: str,
        reaction: str,
        value: float | None = None,
        fault_start_s: float | None = None,
    ) -> None:
        """A monitor's detection this tick: one episode while it lasts, with its reaction and
        the latency from ``fault_start_s`` (the injected fault's start; None: none known)."""
        cause = f"detect:{monitor}"
        new = cause not in self._open
        self.active(t, "detection", cause, value)
        if new:
            ep = self._open[cause]
            ep["monitor"] = monitor
            ep["reaction"] = reaction
            ep["latency_s"] = (
                None if fault_start_s is None else round(float(t) - float(fault_start_s), 6)
            )

    def detections(self) -> list[dict]:
        return [f for f in self.faults if f["kind"] == "detection"]

    def clear(self, t: float, cause: str) -> None:
        ep = self._open.pop(cause, None)
        if ep is not None:
            ep["end_time_s"] = float(t)

    def update(
        self, t: float, kind: str, cause: str, hit: bool, value: float | None = None
    ) -> None:
        if hit:
            self.active(t, kind, cause, value)
        elif cause in self._open:
            self.clear(t, cause)

    def reset(self) -> None:
        self.faults.clear()
        self._open.clear()
        self._limits.clear()


class Watchdog:
    """Assistance scale in [0, 1], ramped down on bad sensor data and back up after recovery."""

    def __init__(self, limits: SafetyLimits, log: FaultLog) -> None:
        self.limits, self.log = limits, log
        self.reset()

    def reset(self) -> None:
        self.scale = 1.0
        self._t_last: float | None = None
        self._good_since: float | None = 0.0
        self._bad: set[str] = set()

    def update(self, t: float, problems: dict[str, str]) -> float:
        """``problems``: sensor -> ``"missing" | "non_finite" | "stale"`` for every bad sensor
        this tick (empty when all are good). Returns the assistance scale."""
        lim = self.limits
        dt = 0.0 if self._t_last is None else max(0.0, t - self._t_last)
        self._t_last = t
        now_bad = set()
        for sensor, what in problems.items():
            cause = f"{what}:{sensor}"
            now_bad.add(cause)
            self.log.active(t, "fallback", cause)
        for cause in self._bad - now_bad:
            self.log.clear(t, cause)
        self._bad = now_bad
        if now_bad:
            self._good_since = None
            self.scale = max(0.0, self.scale - dt / lim.ramp_down_s)
        else:
            if self._good_since is None:
                self._good_since = t
            if t - self._good_since >= lim.recover_after_s:
                self.scale = min(1.0, self.scale + dt / lim.ramp_up_s)
        return self.scale


class TorqueLimiter:
    """Clip a torque reference to +-max and its rate to +-max rate; log the hits."""

    def __init__(self, limits: SafetyLimits, log: FaultLog, dt_s: float) -> None:
        self.limits, self.log, self.dt = limits, log, float(dt_s)
        self.max_step = limits.max_torque_rate_nm_s * self.dt
        self.reset()

    def reset(self, tau0: float = 0.0) -> None:
        self.tau = float(tau0)

    def __call__(self, t: float, tau: float) -> float:
        tmax = self.limits.max_torque_nm
        hit_t = False
        bad = not math.isfinite(tau)
        self.log.update(t, "fallback", "non_finite:torque_reference", bad)
        if bad:
            tau = 0.0
        if tau > tmax:
            hit_t, v, tau = True, tau, tmax
        elif tau < -tmax:
            hit_t, v, tau = True, tau, -tmax
        self.log.update(t, "limit", "torque_limit", hit_t, v if hit_t else None)
        step = tau - self.tau
        ms = self.max_step
        hit_r = step > ms or step < -ms
        if hit_r:
            tau = self.tau + (ms if step > 0 else -ms)
        self.log.update(t, "limit", "torque_rate_limit", hit_r, step / self.dt if hit_r else None)
        self.tau = tau
        return tau


#: Monitor -> reaction (docs/controllers.md, "Safety"): ``ramp_down`` (the watchdog ramps the
#: assistance to 0 over ``ramp_down_s``, back up after recovery), ``redundant`` (the SEA loop
#: stays closed on the encoder that agrees, motor angle minus link angle or the spring
#: encoder, while ramping down), ``cut`` (motor current 0 at once, then the ramp-down).
REACTIONS = {
    "imu_sensor": "ramp_down",
    "imu_gyro_stuck": "ramp_down",
    "imu_accel_stuck": "ramp_down",
    "imu_bias": "ramp_down",
    "imu_gravity": "ramp_down",
    "imu_gyro_noise": "ramp_down",
    "sea_sensor": "redundant+ramp_down",
    "sea_encoder_stuck": "redundant+ramp_down",
    "motor_encoder_stuck": "redundant+ramp_down",
    "motor_encoder_stale": "redundant+ramp_down",
    "encoder_consistency": "redundant+ramp_down",
    "over_torque": "cut+ramp_down",
    "torque_runaway": "cut+ramp_down",
    "motor_no_current": "cut+ramp_down",
    "actuator_derate": "ramp_down",
    "loop_overrun": "cut+ramp_down",
    "perception_link_loss": "fallback_level",
    "camera_blank": "fallback_level",
    "camera_stale": "fallback_level",
    "tof_invalid": "fallback_level",
    "tof_stale": "fallback_level",
    "tof_noise": "fallback_level",
}
#: Thresholds of the monitors (chosen with margin over nominal trials; docs/controllers.md).
CONSISTENCY_RAD = 0.01  # spring encoder vs motor angle - link angle (3 Nm at 300 Nm/rad)
STUCK_SEA_TICKS = 5  # identical spring / motor encoder readings while the other moves
STUCK_IMU_SAMPLES = 10  # identical gyro / accelerometer samples while the links move
IMU_WINDOW_S = 1.0  # gyro integral vs accelerometer tilt change over this window
IMU_RESIDUAL_RAD = 0.25
#: Gyro plausibility: trunk motion is smooth (jerk below ~500 rad/s^3, i.e. a second difference
#: of ~0.05 rad/s between 100 Hz samples), so the RMS second difference of the pitch rate over
#: GYRO_NOISE_SAMPLES samples above GYRO_NOISE_RAD_S means noise or a fault on the gyro (the
#: model's own white noise gives ~0.004 rad/s; nominal trials peak at the figure logged in
#: ``stats["gyro_second_difference_rad_s"]``)
#: Gravity plausibility against the hip encoders: the trunk pitch from the accelerometer
#: (``atan2(-a_x, a_z)``, flexion > 0) plus the hip links' mean angle (flexion < 0) is the
#: thigh's pitch, which a person can only have within [-135, +45] deg (forward < 0): hip
#: flexion 120 deg and extension 30 deg (AAOS range of motion, Greene & Heckman 1994, "The
#: Clinical Measurement of Joint Motion") plus 15 deg of pelvic tilt. A sign-flipped (or
#: otherwise turned) gravity vector adds 180 deg, i.e. lands in the complement [45, 225]: the
#: check separates it for every reachable posture. Nominal lifts: [-29, +7] deg.
#: The check needs a gravity vector to judge: the sagittal specific force at least 0.5 g (body
#: accelerations in lifting stay within ~0.3 g; below it, as on a bench without gravity, the
#: tilt is meaningless and the check is skipped).
GRAVITY_MIN_M_S2 = 0.5 * 9.81
THIGH_PITCH_CENTRE_RAD = math.radians(-45.0)
THIGH_PITCH_HALF_RANGE_RAD = math.radians(90.0)
GYRO_NOISE_SAMPLES = 8
GYRO_NOISE_RAD_S = 0.3
OVER_TORQUE_FACTOR = 1.1  # measured spring torque beyond 1.1 x max_torque_nm
RUNAWAY_ERROR_NM = 8.0  # measured torque this far from the (limited) reference ...
RUNAWAY_TIME_S = 0.05  # ... for this long
DERATE_MIN_NM = 5.0
DERATE_RATIO = 0.4  # DOB estimate beyond 30 % of the motor torque, for DERATE_TIME_S
DERATE_TIME_S = 0.1
NO_CURRENT_TICKS = 5
OVERRUN_FACTOR = 1.5  # a SEA tick later than 1.5 periods after the previous one
#: Safe Stop 1 (IEC 61800-5-2 SS1-t: a controlled stop, then safe torque off), the reaction of
#: a cut and of the motor driver's command timeout: the current ramps to 0 at this fraction of
#: ``max_torque_rate_nm_s``. Closed form, not tuned: the spring and the free rotor are an
#: (all but) undamped second-order pair, ``tau_s'' = w0^2 (tau_m - tau_s)``; a ramp of
#: ``tau_m`` at rate ``-r`` gives ``tau_s' = -r (1 - cos w0 t)`` in ``[-2r, 0]`` and, once
#: at 0, a free swing of amplitude <= ``2r / w0`` whose rate is <= ``2r``: at half the limit
#: the spring torque neither rises nor falls faster than the limit. (A step to 0 rings the
#: spring through zero at ``tau_s w0``: ~1,500 Nm/s from 20 Nm, w0 = 76 rad/s.)
SS1_TORQUE_RATE_FRACTION = 0.5


class Monitors:
    """Plausibility and consistency checks of a real device's safety layer (ISO 13482 /
    IEC 80601-2-78 style). Each ``*_check`` returns the set of monitors that fire this tick;
    the cascade logs them (:meth:`FaultLog.detect`) and reacts (:data:`REACTIONS`)."""

    def __init__(self, limits: SafetyLimits, *, sea_dt: float, imu_dt: float) -> None:
        self.limits, self.sea_dt, self.imu_dt = limits, float(sea_dt), float(imu_dt)
        self._win = max(2, int(round(IMU_WINDOW_S / self.imu_dt)))
        self.reset()

    def reset(self) -> None:
        from collections import deque

        self._g_prev = self._a_prev = None
        self._g_same = self._a_same = 0
        self._link_at_g = self._link_at_a = None
        self._integ = 0.0
        self._hist: deque = deque(maxlen=self._win + 1)
        self._gy: deque = deque(maxlen=3)
        self._d2: deque = deque(maxlen=GYRO_NOISE_SAMPLES)
        self._d_prev = self._q_prev = None
        self._d_same = self._q_same = 0
        self._d_trust: float | None = None
        self.distrust: str | None = None  # "spring" or "motor" encoder
        self._err_t = 0.0
        self._derate_t = 0.0
        self._no_i = 0
        self._t_sea: float | None = None
        self.stats = {
            "imu_residual_rad": 0.0,
            "consistency_rad": 0.0,
            "dob_ratio": 0.0,
            "gyro_second_difference_rad_s": 0.0,
        }

    # -- IMU ---------------------------------------------------------------------------------
    def imu_check(self, g, a, link: float | None) -> set[str]:
        import math as m

        out = set()
        gy = g[1]
        if self._g_prev is not None and list(g) == self._g_prev:
            self._g_same += 1
        else:
            self._g_same, self._link_at_g = 0, link
        if self._a_prev is not None and list(a) == self._a_prev:
            self._a_same += 1
        else:
            self._a_same, self._link_at_a = 0, link
        self._g_prev, self._a_prev = list(g), list(a)
        if link is not None:
            if self._g_same >= STUCK_IMU_SAMPLES and abs(link - self._link_at_g) > 0.005:
                out.add("imu_gyro_stuck")
            if self._a_same >= STUCK_IMU_SAMPLES and abs(link - self._link_at_a) > 0.005:
                out.add("imu_accel_stuck")
        self._gy.append(gy)
        if len(self._gy) == 3:
            g0, g1, g2 = self._gy
            self._d2.append((g2 - 2.0 * g1 + g0) ** 2)
            if len(self._d2) == GYRO_NOISE_SAMPLES:
                rms = m.sqrt(sum(self._d2) / GYRO_NOISE_SAMPLES)
                if rms > self.stats["gyro_second_difference_rad_s"]:
                    self.stats["gyro_second_difference_rad_s"] = rms
                if rms > GYRO_NOISE_RAD_S:
                    out.add("imu_gyro_noise")
        self._integ += gy * self.imu_dt
        tilt = m.atan2(-a[0], a[2])
        if link is not None and a[0] * a[0] + a[2] * a[2] >= GRAVITY_MIN_M_S2**2:
            # the thigh's pitch that the accelerometer's gravity and the hip encoders imply
            phi = tilt + link - THIGH_PITCH_CENTRE_RAD
            phi = (phi + m.pi) % (2 * m.pi) - m.pi
            if abs(phi) > THIGH_PITCH_HALF_RANGE_RAD:
                out.add("imu_gravity")
        self._hist.append((self._integ, tilt))
        if len(self._hist) > self._win:
            i0, t0 = self._hist[0]
            dt = tilt - t0
            dt = (dt + m.pi) % (2 * m.pi) - m.pi
            r = abs((self._integ - i0) - dt)
            if r > self.stats["imu_residual_rad"]:
                self.stats["imu_residual_rad"] = r
            if r > IMU_RESIDUAL_RAD:
                out.add("imu_bias")
        return out

    # -- encoders ----------------------------------------------------------------------------
    def encoder_check(self, d_enc, d_red, *, enc_ok: bool, red_ok: bool):
        """Spring encoder deflection ``d_enc`` vs ``d_red`` = motor angle - link angle.

        Returns ``(trusted deflection or None, monitors)``; :attr:`distrust` names the encoder
        left out."""
        out = set()
        if d_enc is not None and enc_ok and d_enc == self._d_prev:
            self._d_same += 1
        else:
            self._d_same = 0
        if d_red is not None and red_ok and d_red == self._q_prev:
            self._q_same += 1
        else:
            self._q_same = 0
        moved_red = d_red is not None and self._q_prev is not None and d_red != self._q_prev
        moved_enc = d_enc is not None and self._d_prev is not None and d_enc != self._d_prev
        self._d_prev, self._q_prev = d_enc, d_red
        if not enc_ok and not red_ok:
            return None, out
        # an encoder found faulty stays out (latched) also while the other one is unusable:
        # then there is no trusted deflection, and the cascade falls back
        if d_red is None or not red_ok:
            if self.distrust == "spring":
                return None, out
            if d_red is not None:
                self.distrust = "motor"
                out.add("motor_encoder_stale")
            self._d_trust = d_enc
            return d_enc, out
        if not enc_ok:
            if self.distrust == "motor":
                return None, out
            self.distrust = "spring"
            self._d_trust = d_red
            return d_red, out
        if self._d_same >= STUCK_SEA_TICKS and moved_red:
            out.add("sea_encoder_stuck")
        if self._q_same >= STUCK_SEA_TICKS and moved_enc:
            out.add("motor_encoder_stuck")
        diff = abs(d_enc - d_red)
        if diff > self.stats["consistency_rad"]:
            self.stats["consistency_rad"] = diff
        if self.distrust is not None:  # an encoder found faulty stays out (latched)
            out.add("encoder_consistency")
        elif diff > CONSISTENCY_RAD or out:
            out.add("encoder_consistency") if diff > CONSISTENCY_RAD else None
            if "sea_encoder_stuck" in out or self._d_same >= 2 > self._q_same:
                bad = "spring"
            elif "motor_encoder_stuck" in out or self._q_same >= 2 > self._d_same:
                bad = "motor"
            elif self.distrust is not None:
                bad = self.distrust
            else:
                ref = self._d_trust if self._d_trust is not None else d_red
                bad = "spring" if abs(d_enc - ref) > abs(d_red - ref) else "motor"
            self.distrust = bad
        d = d_red if self.distrust == "spring" else d_enc
        self._d_trust = d
        return d, out

    # -- torque and actuator -----------------------------------------------------------------
    def torque_check(self, tau_s: float, tau_ref: float) -> set[str]:
        out = set()
        lim = self.limits
        if abs(tau_s) > OVER_TORQUE_FACTOR * lim.max_torque_nm:
            out.add("over_torque")
        if abs(tau_s - tau_ref) > RUNAWAY_ERROR_NM:
            self._err_t += self.sea_dt
            if self._err_t >= RUNAWAY_TIME_S:
                out.add("torque_runaway")
        else:
            self._err_t = 0.0
        return out

    def actuator_check(self, i_cmd: float, i_sense: float, u: float, w_hat: float) -> set[str]:
        out = set()
        if abs(i_cmd) > 0.5 and abs(i_sense) < 0.1 * abs(i_cmd):
            self._no_i += 1
            if self._no_i >= NO_CURRENT_TICKS:
                out.add("motor_no_current")
        else:
            self._no_i = 0
        if abs(u) > DERATE_MIN_NM:
            ratio = -w_hat / u
            if ratio > self.stats["dob_ratio"]:
                self.stats["dob_ratio"] = ratio
            if ratio > DERATE_RATIO:
                self._derate_t += self.sea_dt
                if self._derate_t >= DERATE_TIME_S:
                    out.add("actuator_derate")
            else:
                self._derate_t = 0.0
        return out

    def loop_check(self, t: float) -> set[str]:
        prev, self._t_sea = self._t_sea, t
        if prev is not None and t - prev > OVERRUN_FACTOR * self.sea_dt:
            return {"loop_overrun"}
        return set()
