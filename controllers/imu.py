"""IMU model: the back plate's MuJoCo gyro and accelerometer, sampled with noise, bias and drift.

The IMU sits at site ``exo/imu`` on body ``exo/back_plate``; its frame is the back frame's
(x forward, y left, z up when standing). Trunk flexion is a rotation about +y (the
``trunk_hinge`` axis): rotating +y tips z towards +x, i.e. forwards. Hence, in the sagittal
plane,

* ``thd = +gyro_y`` (positive while bending forward, i.e. lowering, the paper's convention);
* the accelerometer reads the specific force ``R^T (a - g)``, at rest ``g (-sin theta, 0,
  cos theta)``, so ``theta_acc = atan2(-accel_x, accel_z)`` (positive when bending forward).

Noise model per axis, at ``rate_hz`` (sample period ``T``): ``y = x + b + n`` with white noise
``n ~ N(0, (density * sqrt(rate_hz))^2)`` (density in unit/sqrt(Hz)), a turn-on bias ``b0`` (a
fixed vector plus a seeded draw ``N(0, bias_std^2)``) and a bias random walk
``b_{k+1} = b_k + walk * sqrt(T) * N(0, 1)`` (walk in unit/sqrt(s)). With every term zero the
true signals come back unchanged (bit for bit).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from exolift.errors import InvalidInputError
from exolift.validate import number

#: Index of the gyro/accelerometer axis about which sagittal trunk rotation happens, and its sign.
SAGITTAL_AXIS = 1
SAGITTAL_SIGN = 1.0


def tilt_from_accel(ax: float, az: float) -> float:
    """Sagittal tilt (rad, flexion +) of the IMU from its accelerometer at rest."""
    return math.atan2(-ax, az)


@dataclass(frozen=True)
class ImuConfig:
    """Noise of the IMU (defaults: a consumer MEMS IMU of the MPU-6050/BMI class, rounded up).

    Args:
        gyro_noise_density: white noise, rad/s/sqrt(Hz).
        gyro_bias_rad_s: fixed turn-on bias per axis (rad/s).
        gyro_bias_std_rad_s: std of a seeded random turn-on bias per axis (rad/s).
        gyro_bias_walk: bias random walk, rad/s/sqrt(s).
        accel_noise_density: white noise, m/s^2/sqrt(Hz).
        accel_bias_m_s2: fixed turn-on bias per axis (m/s^2).
        accel_bias_std_m_s2: std of a seeded random turn-on bias per axis (m/s^2).
        accel_bias_walk: bias random walk, m/s^2/sqrt(s).
    """

    gyro_noise_density: float = 2.0e-4
    gyro_bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_bias_std_rad_s: float = 5.0e-3
    gyro_bias_walk: float = 1.0e-4
    accel_noise_density: float = 2.0e-3
    accel_bias_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_bias_std_m_s2: float = 0.03
    accel_bias_walk: float = 1.0e-3

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            key = f"ImuConfig.{name}"
            if name.endswith(("_rad_s", "_m_s2")) and "std" not in name:  # fixed bias vectors
                if not isinstance(value, tuple | list) or len(value) != 3:
                    raise InvalidInputError(
                        f"{key} must be 3 numbers (x, y, z), got {value!r}; pass a 3-vector"
                    )
                value = tuple(number(f"{key}[{i}]", v) for i, v in enumerate(value))
            else:
                value = number(key, value, ge=0.0)
            object.__setattr__(self, name, value)

    @classmethod
    def ideal(cls) -> ImuConfig:
        """No noise, no bias, no drift: the IMU returns MuJoCo's sensors exactly."""
        return cls(0.0, (0.0, 0.0, 0.0), 0.0, 0.0, 0.0, (0.0, 0.0, 0.0), 0.0, 0.0)

    @property
    def is_ideal(self) -> bool:
        return self == ImuConfig.ideal()

    def as_dict(self) -> dict:
        return asdict(self)


class ImuModel:
    """Samples the true gyro and accelerometer with the noise of ``config``.

    Call :meth:`sample` once per IMU period (``1 / rate_hz``); noise is drawn from ``rng`` in
    blocks so a sample costs a few hundred nanoseconds.
    """

    _BLOCK = 512

    def __init__(self, config: ImuConfig, *, rate_hz: float, rng: np.random.Generator) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise InvalidInputError(f"IMU rate_hz={rate_hz!r} must be positive")
        self.config = config
        self.rate_hz = float(rate_hz)
        self.rng = rng
        self._ideal = config.is_ideal
        self.reset()

    def reset(self) -> None:
        c = self.config
        self.gyro_bias = np.asarray(c.gyro_bias_rad_s, float) + (
            self.rng.normal(0.0, c.gyro_bias_std_rad_s, 3) if c.gyro_bias_std_rad_s > 0 else 0.0
        )
        self.accel_bias = np.asarray(c.accel_bias_m_s2, float) + (
            self.rng.normal(0.0, c.accel_bias_std_m_s2, 3) if c.accel_bias_std_m_s2 > 0 else 0.0
        )
        self._k = self._BLOCK
        self._block: np.ndarray | None = None

    def _refill(self) -> None:
        c = self.config
        sq_rate = math.sqrt(self.rate_hz)
        sq_dt = math.sqrt(1.0 / self.rate_hz)
        z = self.rng.standard_normal((self._BLOCK, 12))
        scale = np.array(
            [c.gyro_noise_density * sq_rate] * 3
            + [c.accel_noise_density * sq_rate] * 3
            + [c.gyro_bias_walk * sq_dt] * 3
            + [c.accel_bias_walk * sq_dt] * 3
        )
        z *= scale
        # bias random walk: cumulative sum within the block on top of the current bias
        walk = np.cumsum(z[:, 6:], axis=0)
        bias = np.concatenate([self.gyro_bias, self.accel_bias])
        z[:, 6:] = bias + walk
        self.gyro_bias = z[-1, 6:9].copy()
        self.accel_bias = z[-1, 9:12].copy()
        # measurement = true + bias(before this step's walk increment) + white noise
        prev_bias = np.vstack([bias, z[:-1, 6:]])
        z[:, 0:6] += prev_bias
        self._block = z[:, 0:6].tolist()
        self._k = 0

    def sample(self, gyro, accel) -> tuple[list[float], list[float]]:
        """One IMU sample: (gyro rad/s, accel m/s^2) as 3-lists, from the true 3-vectors."""
        if self._ideal:
            return [float(gyro[0]), float(gyro[1]), float(gyro[2])], [
                float(accel[0]),
                float(accel[1]),
                float(accel[2]),
            ]
        if self._k >= self._BLOCK:
            self._refill()
        e = self._block[self._k]
        self._k += 1
        return [gyro[0] + e[0], gyro[1] + e[1], gyro[2] + e[2]], [
            accel[0] + e[3],
            accel[1] + e[4],
            accel[2] + e[5],
        ]
