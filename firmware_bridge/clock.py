"""Autopilot time (``time_boot_ms``/``time_usec``) mapped onto the module's monotonic clock.

Model: ``t_local = offset_s + t_remote / rate``, where ``rate`` is autopilot seconds per local
second (1 for a real autopilot up to crystal drift, the speed-up factor for a SITL run faster
than real time). Each received message gives a pair ``(t_remote, t_local_rx)`` with
``t_local_rx = offset + t_remote / rate + delay`` and ``delay >= 0`` (transport, queuing, and the
time until the loop polls). The mapping is therefore the *lower envelope* of the pairs: the
messages read soonest after they were stamped. It is estimated over a sliding window as

1. split the window into bins of autopilot time and keep, per bin, the pair with the smallest
   residual ``t_local - t_remote / rate`` (the least-delayed message of that bin);
2. fit a line through those minima (least squares) → ``1 / rate``;
3. shift the line down to touch the lowest pair → ``offset``.

Jitter and bursts only ever add delay, so they do not move the envelope; a slow drift or a
speed-up shows as the slope. A sample that disagrees with the current mapping by more than a
tolerance is held apart: one nonsensical timestamp (a corrupted or injected message) is dropped,
while a run of mutually consistent ones that all lie in the past means the autopilot rebooted
(its clock restarted) and the mapping is rebuilt from them (:attr:`ClockSync.n_resets`).

Pure arithmetic on numbers passed in: no clock is read here, so it is tested with synthetic jitter.
"""
from __future__ import annotations

from collections import deque

import numpy as np

__all__ = ["ClockSync"]


class ClockSync:
    """Robust autopilot→local time mapping (see the module docstring).

    Parameters
    ----------
    window_s : local seconds of pairs kept for the fit.
    n_bins : bins of the lower-envelope fit.
    min_span_s : autopilot-time span below which the rate is not estimated (``nominal_rate`` is used).
    nominal_rate : autopilot seconds per local second assumed until the rate can be estimated.
    tolerance_s : how far (autopilot s) a sample may disagree with the mapping and still be used;
        the allowance grows by ``tolerance_frac`` of the time since the last accepted sample.
    reset_after : consistent outlying samples (all in the past) that mean the autopilot rebooted.
    bucket_s : local seconds per envelope bucket (its least-delayed pair is kept; a fit runs
        once per bucket, so the cost does not grow with the message rate).
    """

    def __init__(
        self,
        *,
        window_s: float = 10.0,
        n_bins: int = 8,
        min_span_s: float = 1.0,
        nominal_rate: float = 1.0,
        tolerance_s: float = 0.5,
        tolerance_frac: float = 0.2,
        reset_after: int = 8,
        bucket_s: float = 0.05,
    ):
        if not window_s > 0 or n_bins < 2 or not nominal_rate > 0 or reset_after < 2:
            raise ValueError(
                f"ClockSync: need window_s > 0, n_bins >= 2, nominal_rate > 0, reset_after >= 2; "
                f"got {window_s}, {n_bins}, {nominal_rate}, {reset_after}"
            )
        self.window_s = float(window_s)
        self.n_bins = int(n_bins)
        self.min_span_s = float(min_span_s)
        self.nominal_rate = float(nominal_rate)
        self.tolerance_s = float(tolerance_s)
        self.tolerance_frac = float(tolerance_frac)
        self.reset_after = int(reset_after)
        self.bucket_s = float(bucket_s)
        self.n_resets = 0
        self.n_rate_changes = 0
        self.n_rejected = 0
        self._prior_slope = 1.0 / self.nominal_rate
        self._clear()

    def _clear(self) -> None:
        # Completed buckets: the least-delayed pair of each ``bucket_s`` of local time. Within a
        # bucket the slope hardly changes the ranking, so keeping only its minimum loses nothing
        # the envelope fit needs, and bounds memory and fit cost at any message rate.
        self._pairs: deque[tuple[float, float]] = deque()
        self._bucket: list | None = None  # [end_l, best_r, best_l]
        self._outliers: deque[tuple[float, float]] = deque()
        self._slope = self._prior_slope  # local s per autopilot s
        self._offset: float | None = None
        self._last: tuple[float, float] | None = None
        self._first_r: float | None = None
        self._n = 0
        self._warm = True

    # -- state ------------------------------------------------------------------------------
    @property
    def valid(self) -> bool:
        """True once at least one sample has been accepted."""
        return self._offset is not None

    @property
    def rate_known(self) -> bool:
        """True once the rate has been estimated (rather than assumed ``nominal_rate``)."""
        return self._offset is not None and not self._warm

    @property
    def rate(self) -> float:
        """Autopilot seconds per local second (the SITL speed-up; ~1 for real hardware)."""
        return 1.0 / self._slope

    @property
    def latest_remote_s(self) -> float | None:
        """Autopilot time of the newest accepted sample."""
        return self._last[0] if self._last else None

    def reset(self, *, keep_rate: bool = True) -> None:
        """Forget the mapping (e.g. after a link loss, when the autopilot may have rebooted).

        ``keep_rate``: start again from the rate estimated so far (a rebooted SITL keeps its
        speed-up) instead of ``nominal_rate``; it is re-estimated either way."""
        if not keep_rate:
            self._prior_slope = 1.0 / self.nominal_rate
        self._clear()

    # -- conversion -----------------------------------------------------------------------------
    def to_local(self, t_remote_s):
        """Local time (s) of autopilot time ``t_remote_s`` (scalar or array)."""
        if self._offset is None:
            raise ValueError("ClockSync.to_local: no sample observed yet")
        if np.ndim(t_remote_s):
            return self._offset + np.asarray(t_remote_s, dtype=np.float64) * self._slope
        return self._offset + float(t_remote_s) * self._slope

    def to_remote(self, t_local_s):
        """Autopilot time (s) of local time ``t_local_s`` (scalar or array)."""
        if self._offset is None:
            raise ValueError("ClockSync.to_remote: no sample observed yet")
        if np.ndim(t_local_s):
            return (np.asarray(t_local_s, dtype=np.float64) - self._offset) / self._slope
        return (float(t_local_s) - self._offset) / self._slope

    # -- update ---------------------------------------------------------------------------------
    def observe(self, t_remote_s: float, t_local_s: float) -> str:
        """Fold in one (autopilot stamp, local receive time) pair.

        Returns
        -------
        "ok" if used, "outlier" if held apart (the message's timestamp is not trustworthy),
        "reset" if this sample completed the evidence of a restarted autopilot clock (the mapping
        was rebuilt; the caller should treat the autopilot as rebooted).
        """
        r, l = float(t_remote_s), float(t_local_s)
        if not (np.isfinite(r) and np.isfinite(l)) or r < 0:
            self.n_rejected += 1
            return "outlier"
        if self._offset is None:
            self._accept(r, l)
            self._offset = l - r * self._slope
            return "ok"
        lr, ll = self._last
        # Predicted autopilot time now; delay only makes the real stamp *older* than predicted.
        pred = self.to_remote(l)
        tol = self.tolerance_s + self.tolerance_frac * abs(l - ll) * self.rate
        if self._warm:
            # Rate not known yet: accept time that moves forward no faster than 100x real time.
            ok = lr - 0.05 <= r <= lr + (l - ll) * 100.0 + self.tolerance_s
        else:
            ok = pred - tol - self._max_delay_remote() <= r <= pred + tol
        if ok:
            self._outliers.clear()
            self._accept(r, l)
            return "ok"
        return self._hold_outlier(r, l)

    def _max_delay_remote(self) -> float:
        # Messages can sit in a socket buffer while the loop is busy: allow a generous delay.
        return 2.0 * self.rate

    def _update_warm(self) -> None:
        if self._warm and self._n >= 2 * self.n_bins and self._last[0] - self._first_r >= self.min_span_s:
            self._warm = False
            self._fit()  # leave warm-up with an estimated rate, not the assumed one

    def _hold_outlier(self, r: float, l: float) -> str:
        self.n_rejected += 1
        out = self._outliers
        out.append((r, l))
        while out and l - out[0][1] > 2.0:
            out.popleft()
        if len(out) >= self.reset_after:
            rs = np.array([p[0] for p in out])
            ls = np.array([p[1] for p in out])
            # Consistent among themselves (one clock) and all behind what we had: a reboot.
            resid = ls - rs * self._slope
            consistent = np.all(np.diff(rs) >= -0.05) and np.all(np.diff(rs) <= np.diff(ls) * 100.0 + 0.05)
            if consistent and rs.max() < self._last[0] - self.tolerance_s:
                # All in the past of what we had: the autopilot clock restarted (a reboot).
                pairs = list(out)
                self._clear()
                for pr, pl in pairs:
                    self._accept(pr, pl)
                self._offset = min(pl - pr * self._slope for pr, pl in pairs)
                self.n_resets += 1
                return "reset"
            if consistent and rs.min() > self._last[0]:
                # Ahead and self-consistent: the rate changed (SITL speed-up changed). Re-learn it
                # from the new samples only (the old ones follow the old rate).
                pairs = list(out)
                self._clear()
                for pr, pl in pairs:
                    self._accept(pr, pl)
                self._offset = min(pl - pr * self._slope for pr, pl in pairs)
                self.n_rate_changes += 1
                return "ok"
        return "outlier"

    def _accept(self, r: float, l: float) -> None:
        self._last = (r, l)
        self._n += 1
        if self._first_r is None:
            self._first_r = r
        if self._offset is not None:
            # A new least-delayed sample lowers the envelope at once (no need to wait for a fit).
            resid = l - r * self._slope
            if resid < self._offset:
                self._offset = resid
        b = self._bucket
        if b is None:
            self._bucket = [l + self.bucket_s, r, l]
        elif l < b[0]:
            if l - r * self._slope < b[2] - b[1] * self._slope:
                b[1], b[2] = r, l
        else:
            p = self._pairs
            p.append((b[1], b[2]))
            while p and l - p[0][1] > self.window_s:
                p.popleft()
            self._bucket = [l + self.bucket_s, r, l]
            if not self._warm:
                self._fit()
        if self._warm:
            self._update_warm()

    def _rate_changed_midway(self, r: np.ndarray, l: np.ndarray, slope: float) -> bool:
        """If the older and newer halves of the window follow different rates (a SITL speed-up
        changed), drop the older half and fit again; True if it did."""
        h = len(r) // 2
        if len(r) < 16 or l[h] - l[0] < 2.0 or l[-1] - l[h] < 2.0:
            return False  # halves too short for their slopes to be compared
        s_old = np.polyfit(r[:h], l[:h], 1)[0]
        s_new = np.polyfit(r[h:], l[h:], 1)[0]
        if not (np.isfinite(s_old) and np.isfinite(s_new)) or abs(s_new / s_old - 1.0) < 0.02:
            return False
        keep = r[h]
        while self._pairs and self._pairs[0][0] < keep:
            self._pairs.popleft()
        self.n_rate_changes += 1
        self._fit()
        return True

    def _fit(self) -> None:
        pts = list(self._pairs)
        if self._bucket is not None:
            pts.append((self._bucket[1], self._bucket[2]))
        arr = np.asarray(pts, dtype=np.float64)
        r, l = arr[:, 0], arr[:, 1]
        span = r[-1] - r[0]
        slope = self._slope
        if span >= self.min_span_s and len(r) >= 3:
            nb = min(self.n_bins, len(r))
            for _ in range(2):  # the bin minima depend on the slope; one refinement suffices
                resid = l - r * slope
                bins = np.minimum(((r - r[0]) / span * nb).astype(int), nb - 1)
                order = np.lexsort((resid, bins))  # per bin, smallest residual first
                first = np.r_[True, np.diff(bins[order]) != 0]
                mins = order[first]
                if len(mins) < 3:
                    break
                s, _ = np.polyfit(r[mins], l[mins], 1)
                if not (np.isfinite(s) and 1e-3 < s < 1e3):
                    break
                slope = float(s)
            if self._rate_changed_midway(r, l, slope):
                return
        else:
            slope = self._prior_slope
        self._slope = slope
        if span >= self.min_span_s:
            self._prior_slope = slope
        self._offset = float(np.min(l - r * slope))
