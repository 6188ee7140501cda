"""Attitude change between two frame times from body rate samples (gyro).

``R_b0_b1`` is the attitude of the body at ``t1`` expressed in the body at ``t0``
(``v_b0 = R_b0_b1 @ v_b1``). With body rates ``w`` (rad/s, FRD) the attitude obeys
``dR/dt = R [w]x``, so each sub-interval multiplies on the right, in time order.

Rates arrive at their own rate and on their own schedule, not at the frame times: the rate at each
frame time is linearly interpolated between the neighbouring samples, and the rates are taken as
piecewise linear between samples. Each sub-interval of length ``h`` with end rates ``wa, wb`` is
integrated with the first two Magnus terms

    theta = h (wa + wb) / 2 + h**2 / 12 * (wa x wb),    R_step = exp([theta]x),

which is exact up to O(h**5) for linearly varying rates (the midpoint rule alone, the first term,
is O(h**3) per step and is what "midpoint/exponential map" integration means). The steps are
composed as unit quaternions. What remains is the error of taking the true rates as piecewise
linear between samples: second order in the gyro period (tests: ~1.5e-5 rad per 33 ms frame
interval at 200 Hz for rates up to 3 rad/s).
"""
from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np

__all__ = ["RotationEstimate", "integrate_rates", "GyroBuffer"]


@dataclass(frozen=True, eq=False)
class RotationEstimate:
    """Integrated body rotation between two times.

    Attributes
    ----------
    R_b0_b1 : (3, 3) float64 rotation body(t0) <- body(t1); identity when invalid.
    t0_s, t1_s : the interval (s).
    n_samples : gyro samples strictly inside the interval (plus the interpolated ends).
    valid : bool; False when the interval is not covered by finite samples.
    reason : str, empty when valid.
    """

    R_b0_b1: np.ndarray
    t0_s: float
    t1_s: float
    n_samples: int
    valid: bool
    reason: str = ""

    @property
    def rotvec_rad(self) -> np.ndarray:
        """(3,) rotation vector of ``R_b0_b1`` (body frame, rad)."""
        from ..geometry import so3_log

        return so3_log(self.R_b0_b1)


def _invalid(t0_s, t1_s, reason: str) -> RotationEstimate:
    return RotationEstimate(np.eye(3), float(t0_s), float(t1_s), 0, False, reason)


def _lerp_rows(t: np.ndarray, w: np.ndarray, tq: float) -> np.ndarray:
    """Rates linearly interpolated at ``tq`` (held constant beyond the ends, like np.interp)."""
    i = int(np.searchsorted(t, tq, side="right"))
    if i <= 0:
        return w[0]
    if i >= len(t):
        return w[-1]
    frac = (tq - t[i - 1]) / (t[i] - t[i - 1])
    return w[i - 1] + frac * (w[i] - w[i - 1])


def _integrate_window(t: list, w: list, t0: float, t1: float) -> np.ndarray:
    """Product of Magnus steps over knots [t0, samples in (t0, t1), t1].

    ``t`` (M,) and ``w`` (M, 3) as Python lists: the few samples around one frame interval
    (increasing, finite, covering [t0, t1] up to the hold margin). On Python floats: numpy's
    per-call overhead would cost more than this arithmetic; the loop runs over gyro samples, never
    over pixels or corners.
    """
    def rate_at(tq: float) -> list:
        # Linear interpolation, holding the end values beyond the samples (like np.interp).
        if tq <= t[0]:
            return w[0]
        if tq >= t[-1]:
            return w[-1]
        i = next(j for j in range(1, len(t)) if t[j] > tq)
        f = (tq - t[i - 1]) / (t[i] - t[i - 1])
        return [a + f * (b - a) for a, b in zip(w[i - 1], w[i])]

    inside = [j for j in range(len(t)) if t0 < t[j] < t1]
    tk = [t0] + [t[j] for j in inside] + [t1]
    wk = [rate_at(t0)] + [w[j] for j in inside] + [rate_at(t1)]
    theta = []
    for k in range(len(tk) - 1):
        h = tk[k + 1] - tk[k]
        (ax, ay, az), (bx, by, bz) = wk[k], wk[k + 1]
        c = h * h / 12.0  # second Magnus term: h²/12 (wa x wb)
        theta.append((h * (ax + bx) / 2.0 + c * (ay * bz - az * by),
                      h * (ay + by) / 2.0 + c * (az * bx - ax * bz),
                      h * (az + bz) / 2.0 + c * (ax * by - ay * bx)))
    # Compose the steps as unit quaternions, in time order (R = R_1 R_2 ... R_S). A loop over
    # the handful of gyro samples in one frame interval, on Python floats: cheaper than numpy's
    # per-call overhead on 3-vectors, and not a loop over pixels or corners.
    qw, qx, qy, qz = 1.0, 0.0, 0.0, 0.0
    for tx, ty, tz in theta:
        ang = math.sqrt(tx * tx + ty * ty + tz * tz)
        c = math.cos(0.5 * ang)
        s = 0.5 - ang * ang / 48.0 if ang < 1e-4 else math.sin(0.5 * ang) / ang  # sin(ang/2)/ang
        bx, by, bz = s * tx, s * ty, s * tz
        qw, qx, qy, qz = (qw * c - qx * bx - qy * by - qz * bz,
                          qw * bx + qx * c + qy * bz - qz * by,
                          qw * by - qx * bz + qy * c + qz * bx,
                          qw * bz + qx * by - qy * bx + qz * c)
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
    return np.array([
        [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)],
        [2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)],
        [2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)],
    ])


def integrate_rates(
    t_s: np.ndarray,
    rates_rad_s: np.ndarray,
    t0_s: float,
    t1_s: float,
    *,
    max_extrapolation_s: float = 0.01,
) -> RotationEstimate:
    """Rotation of the body between ``t0_s`` and ``t1_s`` from gyro samples.

    Parameters
    ----------
    t_s : (M,) float64 sample times (s), strictly increasing.
    rates_rad_s : (M, 3) float64 body rates (rad/s, FRD: roll, pitch, yaw rate).
    t0_s, t1_s : interval (s), ``t0_s <= t1_s``, on the same clock as ``t_s``.
    max_extrapolation_s : how far the interval may reach beyond the first/last sample; there the
        end rate is held constant. Further than this → invalid (the rates are not known).

    Returns
    -------
    RotationEstimate with ``R_b0_b1`` (``v_b0 = R_b0_b1 @ v_b1``); ``valid=False`` with a reason
    when the samples do not cover the interval, contain NaN/inf, or their times do not increase.

    Raises
    ------
    ValueError for arrays of the wrong shape (a programming error, not a data problem).
    """
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    w = np.asarray(rates_rad_s, dtype=np.float64)
    if w.ndim != 2 or w.shape != (len(t), 3):
        raise ValueError(f"rates_rad_s must have shape ({len(t)}, 3) to match t_s, got {w.shape}")
    if not max_extrapolation_s >= 0:
        raise ValueError(f"max_extrapolation_s must be >= 0, got {max_extrapolation_s}")
    t0, t1 = float(t0_s), float(t1_s)
    if not (np.isfinite(t0) and np.isfinite(t1)):
        return _invalid(t0, t1, f"non-finite interval [{t0}, {t1}]")
    if t1 < t0:
        return _invalid(t0, t1, f"interval runs backwards: t1_s={t1} < t0_s={t0}")
    if len(t) == 0:
        return _invalid(t0, t1, "no gyro samples")
    # One comparison checks both order and finiteness of the times (NaN compares False).
    if not np.all(t[1:] > t[:-1]) or not np.isfinite(t[0]) or not np.isfinite(t[-1]):
        return _invalid(t0, t1, "gyro sample times are not finite and increasing")
    return _integrate_checked(t, w, t0, t1, max_extrapolation_s)


def _integrate_checked(t: np.ndarray, w: np.ndarray, t0: float, t1: float, margin: float) -> RotationEstimate:
    """:func:`integrate_rates` after the shape and time-order checks (``t`` increasing, finite)."""
    # Only the samples that shape the interval matter (the neighbours of its ends included): a bad
    # rate sample elsewhere in the buffer does not invalidate this interval.
    lo = max(int(np.searchsorted(t, t0, side="right")) - 1, 0)
    hi = min(int(np.searchsorted(t, t1, side="left")) + 1, len(t))
    tw, ww = t[lo:hi].tolist(), w[lo:hi].tolist()
    if not math.isfinite(math.fsum(v for row in ww for v in row)):
        return _invalid(t0, t1, "non-finite gyro rates in the interval")
    if t0 < tw[0] - margin or t1 > tw[-1] + margin:
        return _invalid(
            t0, t1,
            f"gyro samples [{tw[0]:.4f}, {tw[-1]:.4f}] s do not cover [{t0:.4f}, {t1:.4f}] s "
            f"(margin {margin:g} s)")
    if t1 == t0:
        return RotationEstimate(np.eye(3), t0, t1, 0, True, "")
    n_inside = sum(1 for v in tw if t0 < v < t1)
    return RotationEstimate(_integrate_window(tw, ww, t0, t1), t0, t1, n_inside + 2, True, "")


class GyroBuffer:
    """The recent gyro samples, as they arrive one by one, for :func:`integrate_rates`.

    Samples with NaN/inf values or with a time not after the newest sample are not stored; they
    are counted in :attr:`rejected` (by reason) instead of raising, since they are telemetry data.

    Parameters
    ----------
    max_age_s : samples older than the newest minus this are dropped.
    max_extrapolation_s : passed to :func:`integrate_rates`; also the reach of :meth:`rates_at`.
    """

    def __init__(self, max_age_s: float = 2.0, max_extrapolation_s: float = 0.01):
        if not (np.isfinite(max_age_s) and max_age_s > 0):
            raise ValueError(f"max_age_s must be finite and > 0, got {max_age_s}")
        if not (np.isfinite(max_extrapolation_s) and max_extrapolation_s >= 0):
            raise ValueError(f"max_extrapolation_s must be finite and >= 0, got {max_extrapolation_s}")
        self.max_age_s = float(max_age_s)
        self.max_extrapolation_s = float(max_extrapolation_s)
        self._t = np.empty(256)
        self._w = np.empty((256, 3))
        self._n = 0
        self.rejected: dict[str, int] = {"non-finite": 0, "time not increasing": 0}

    def __len__(self) -> int:
        return self._n

    @property
    def t_s(self) -> np.ndarray:
        """(M,) stored sample times (a view; do not modify)."""
        return self._t[: self._n]

    @property
    def rates_rad_s(self) -> np.ndarray:
        """(M, 3) stored body rates (a view; do not modify)."""
        return self._w[: self._n]

    def clear(self) -> None:
        self._n = 0

    def add(self, t_s: float, rates_rad_s) -> bool:
        """Store one sample; returns False (and counts why) when it is rejected."""
        t = float(t_s)
        w = np.asarray(rates_rad_s, dtype=np.float64).reshape(3)
        if not (np.isfinite(t) and np.all(np.isfinite(w))):
            self.rejected["non-finite"] += 1
            return False
        if self._n and t <= self._t[self._n - 1]:
            self.rejected["time not increasing"] += 1
            return False
        if self._n == len(self._t):
            self._make_room(t)
        self._t[self._n] = t
        self._w[self._n] = w
        self._n += 1
        return True

    def _make_room(self, t_new: float) -> None:
        keep = np.searchsorted(self._t[: self._n], t_new - self.max_age_s, side="left")
        m = self._n - keep
        if m > 0.75 * len(self._t):  # still nearly full: grow (amortised O(1) per sample)
            t2, w2 = np.empty(2 * len(self._t)), np.empty((2 * len(self._t), 3))
        else:
            t2, w2 = self._t, self._w
        t2[:m] = self._t[keep : self._n]
        w2[:m] = self._w[keep : self._n]
        self._t, self._w, self._n = t2, w2, m

    def rates_at(self, t_s: float) -> np.ndarray:
        """(3,) body rates linearly interpolated at ``t_s``; NaN outside the buffer (± margin)."""
        t = self.t_s
        if not len(t) or not (t[0] - self.max_extrapolation_s <= t_s <= t[-1] + self.max_extrapolation_s):
            return np.full(3, np.nan)
        return _lerp_rows(t, self.rates_rad_s, float(t_s)).copy()

    def integrate(self, t0_s: float, t1_s: float) -> RotationEstimate:
        """Rotation ``R_b0_b1`` between two (frame) times; see :func:`integrate_rates`."""
        t0, t1 = float(t0_s), float(t1_s)
        if not (math.isfinite(t0) and math.isfinite(t1)):
            return _invalid(t0, t1, f"non-finite interval [{t0}, {t1}]")
        if t1 < t0:
            return _invalid(t0, t1, f"interval runs backwards: t1_s={t1} < t0_s={t0}")
        if self._n == 0:
            return _invalid(t0, t1, "no gyro samples")
        # add() keeps the times finite and increasing: skip integrate_rates' O(M) order check.
        return _integrate_checked(self.t_s, self.rates_rad_s, t0, t1, self.max_extrapolation_s)
