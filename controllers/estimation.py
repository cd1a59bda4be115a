"""Trunk state from the IMU: theta (complementary filter), thd (gyro), thdd (filtered derivative).

* ``theta_k = alpha * (theta_{k-1} + T * gyro_k) + (1 - alpha) * theta_acc_k`` with
  ``alpha = 0.98`` (the paper). At the IMU rate ``1/T`` this is a first-order crossover with
  time constant ``alpha * T / (1 - alpha)`` (0.49 s at 100 Hz): the integrated gyro dominates
  above its corner frequency, the accelerometer's tilt below it (no drift from gyro bias, but a
  steady error of ``tau_c * bias``).
* ``thd = gyro`` (sagittal axis, no differentiation).
* ``thdd = H(z) thd`` with ``H(s) = s / (tau s + 1)``, ``tau = 0.3 s``, discretised by the
  bilinear (Tustin) transform ``s = (2/T)(z-1)/(z+1)``:
  ``H(z) = b0 (1 - z^-1) / (1 + a1 z^-1)``, ``b0 = 2 / (2 tau + T)``,
  ``a1 = (T - 2 tau) / (2 tau + T)``. Tustin keeps the filter stable at any rate and its gain
  at DC (0) and, up to frequency warping (< 0.1 % at 0.53 Hz and 100 Hz), its corner.
"""

from __future__ import annotations

from exolift.controllers.imu import SAGITTAL_AXIS, SAGITTAL_SIGN, tilt_from_accel
from exolift.errors import InvalidInputError

COMPLEMENTARY_ALPHA = 0.98
DERIVATIVE_TAU_S = 0.3


def filtered_derivative_coeffs(
    tau_s: float, dt_s: float
) -> tuple[tuple[float, float], tuple[float, float]]:
    """(b, a) of the Tustin discretisation of ``s / (tau s + 1)`` at period ``dt_s``."""
    if not (tau_s > 0 and dt_s > 0):
        raise InvalidInputError("tau_s and dt_s must be positive")
    den = 2.0 * tau_s + dt_s
    b0 = 2.0 / den
    return (b0, -b0), (1.0, (dt_s - 2.0 * tau_s) / den)


class FilteredDerivative:
    """``y = s / (tau s + 1) x`` at period ``dt_s`` (Tustin)."""

    __slots__ = ("tau_s", "dt_s", "b0", "a1", "x1", "y1")

    def __init__(self, tau_s: float = DERIVATIVE_TAU_S, dt_s: float = 0.01) -> None:
        self.tau_s, self.dt_s = float(tau_s), float(dt_s)
        (self.b0, _), (_, self.a1) = filtered_derivative_coeffs(tau_s, dt_s)
        self.reset()

    def reset(self, x0: float = 0.0) -> None:
        """Start at rest at input ``x0`` (output 0)."""
        self.x1, self.y1 = float(x0), 0.0

    def update(self, x: float) -> float:
        y = self.b0 * (x - self.x1) - self.a1 * self.y1
        self.x1, self.y1 = x, y
        return y


class ComplementaryFilter:
    """Tilt from gyro rate and accelerometer tilt, ``alpha`` weighting the integrated gyro."""

    __slots__ = ("alpha", "dt_s", "theta", "_started")

    def __init__(self, alpha: float = COMPLEMENTARY_ALPHA, dt_s: float = 0.01) -> None:
        if not 0.0 <= alpha < 1.0:
            raise InvalidInputError(f"complementary filter alpha={alpha!r} must be in [0, 1)")
        self.alpha, self.dt_s = float(alpha), float(dt_s)
        self.reset()

    def reset(self, theta0: float | None = None) -> None:
        """Start at ``theta0``; ``None`` starts at the first accelerometer tilt."""
        self.theta = 0.0 if theta0 is None else float(theta0)
        self._started = theta0 is not None

    @property
    def time_constant_s(self) -> float:
        return self.alpha * self.dt_s / (1.0 - self.alpha)

    def update(self, rate: float, theta_acc: float) -> float:
        if not self._started:
            self.theta, self._started = theta_acc, True
            return self.theta
        a = self.alpha
        self.theta = a * (self.theta + self.dt_s * rate) + (1.0 - a) * theta_acc
        return self.theta


class TrunkEstimator:
    """theta, thd, thdd of the trunk from IMU samples at ``dt_s`` (the paper's estimator)."""

    __slots__ = ("cf", "deriv", "theta", "thd", "thdd", "_started")

    def __init__(
        self, dt_s: float, *, alpha: float = COMPLEMENTARY_ALPHA, tau_s: float = DERIVATIVE_TAU_S
    ) -> None:
        self.cf = ComplementaryFilter(alpha, dt_s)
        self.deriv = FilteredDerivative(tau_s, dt_s)
        self.reset()

    def reset(self) -> None:
        self.cf.reset()
        self.deriv.reset()
        self.theta = self.thd = self.thdd = 0.0
        self._started = False

    def update(self, gyro, accel) -> tuple[float, float, float]:
        """One IMU sample (3-vectors) -> (theta rad, thd rad/s, thdd rad/s^2)."""
        thd = SAGITTAL_SIGN * gyro[SAGITTAL_AXIS]
        theta_acc = tilt_from_accel(accel[0], accel[2])
        if not self._started:
            self.deriv.reset(thd)
            self._started = True
        self.theta = self.cf.update(thd, theta_acc)
        self.thd = thd
        self.thdd = self.deriv.update(thd)
        return self.theta, self.thd, self.thdd
