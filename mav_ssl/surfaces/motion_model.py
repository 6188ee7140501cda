"""Motion evidence as a log-likelihood ratio learnt from labelled regions (ζ in the MRF, calibrated).

A superpixel's motion cue is two fractions of its pixels (``motion.motion_cue``): ζ'_i that move as
the ground would (weighted by how much an obstacle would have moved differently) and o_i that are
textured but do not. Their meaning is not linear: o_i = 0.05 is already strong obstacle evidence on
a textured surface, ζ'_i = 0.3 is weak ground evidence, and both at 0 (untextured, or near the focus
of expansion) say nothing. So instead of fixed weights κ_g ζ' − κ_o o, the evidence is the log
ratio of the two labels' likelihoods of (ζ', o), estimated on the labelled training regions by a 2-D
histogram (bins in ``agreement_edges`` × ``inconsistency_edges``) with a Dirichlet (add-α) prior,
and clipped to ±``max_abs``:

    L_i = log P(ζ'_i, o_i | ground) − log P(ζ'_i, o_i | obstacle).

With y ∈ {−1, +1} a field term h_i y_i changes the energy by 2 h_i between the labels, so the
Bayesian combination of an independent cue is h_i += L_i / 2; ``SurfaceParams.kappa_motion``
scales it (1 = as Bayes says if the appearance field were a calibrated log-odds, which it is not:
κ is chosen by cross-validation like the other weights).
"""
from __future__ import annotations

import numpy as np

__all__ = ["MotionLikelihood", "region_truth"]


def region_truth(labels: np.ndarray, ground_mask: np.ndarray, n: int, min_purity: float = 0.9):
    """Per-region ground fraction and purity of a labelled image.

    Returns ``(is_ground (n,) bool, pure (n,) bool)``: majority label, and whether at least
    ``min_purity`` of the region's pixels share it.
    """
    lab = np.asarray(labels).ravel()
    gm = np.asarray(ground_mask, bool).ravel()
    if lab.size != gm.size:
        raise ValueError(f"labels have {lab.size} pixels, ground_mask {gm.size}")
    cnt = np.maximum(np.bincount(lab, minlength=n), 1)
    frac = np.bincount(lab, weights=gm, minlength=n) / cnt
    return frac >= 0.5, np.maximum(frac, 1.0 - frac) >= min_purity


class MotionLikelihood:
    """Histogram estimate of log P(ζ', o | ground) − log P(ζ', o | obstacle).

    Parameters
    ----------
    agreement_edges : increasing bin edges of ζ' (fraction, 0..1; the last bin is closed).
    inconsistency_edges : increasing bin edges of o (fraction, 0..1).
    alpha : add-α (Dirichlet) count added to every bin of each label.
    max_abs : the log ratio is clipped to ±max_abs (nats): a bin seen empty for one label on the
        training set must not veto everything else.
    """

    def __init__(self, agreement_edges=(0.0, 0.05, 0.2, 0.4, 0.6, 0.8, 1.0), inconsistency_edges=(0.0, 0.02, 0.1, 0.25, 0.5, 1.0),
                 alpha: float = 1.0, max_abs: float = 5.0):
        self.agreement_edges = agreement_edges
        self.inconsistency_edges = inconsistency_edges
        self.alpha = alpha
        self.max_abs = max_abs

    def _bins(self, agreement, inconsistent):
        ea = np.asarray(self.agreement_edges, float)
        eo = np.asarray(self.inconsistency_edges, float)
        ia = np.clip(np.searchsorted(ea, np.asarray(agreement, float), side="right") - 1, 0, ea.size - 2)
        io = np.clip(np.searchsorted(eo, np.asarray(inconsistent, float), side="right") - 1, 0, eo.size - 2)
        return ia, io

    def fit(self, agreement, inconsistent, is_ground) -> "MotionLikelihood":
        """Fit from labelled regions: (k,) ζ', (k,) o, (k,) bool (True = ground)."""
        ea = np.asarray(self.agreement_edges, float)
        eo = np.asarray(self.inconsistency_edges, float)
        if ea.size < 2 or eo.size < 2 or np.any(np.diff(ea) <= 0) or np.any(np.diff(eo) <= 0):
            raise ValueError("bin edges must be increasing, at least two each")
        if self.alpha <= 0 or self.max_abs <= 0:
            raise ValueError(f"alpha and max_abs must be > 0, got {self.alpha}, {self.max_abs}")
        a = np.asarray(agreement, float).ravel()
        o = np.asarray(inconsistent, float).ravel()
        g = np.asarray(is_ground, bool).ravel()
        if not (a.size == o.size == g.size):
            raise ValueError(f"agreement, inconsistent, is_ground differ in length: {a.size}, {o.size}, {g.size}")
        ia, io = self._bins(a, o)
        shape = (ea.size - 1, eo.size - 1)
        n_g = np.zeros(shape)
        n_o = np.zeros(shape)
        np.add.at(n_g, (ia[g], io[g]), 1.0)
        np.add.at(n_o, (ia[~g], io[~g]), 1.0)
        k = n_g.size
        lr = np.log((n_g + self.alpha) / (n_g.sum() + k * self.alpha)) - np.log((n_o + self.alpha) / (n_o.sum() + k * self.alpha))
        self.log_ratio_ = np.clip(lr, -self.max_abs, self.max_abs)
        self.counts_ground_ = n_g
        self.counts_obstacle_ = n_o
        return self

    def fit_frames(self, frames, masks, motions, min_purity: float = 0.9) -> "MotionLikelihood":
        """Fit from labelled images: RegionFrames, (H, W) bool ground masks and MotionCues (invalid
        cues and impure regions are left out)."""
        A, O, G = [], [], []
        for f, m, cue in zip(frames, masks, motions):
            if cue is None or not cue.valid:
                continue
            g, pure = region_truth(f.superpixels.labels, m, f.superpixels.n, min_purity)
            A.append(cue.agreement[pure])
            O.append(cue.inconsistent[pure])
            G.append(g[pure])
        if not A:
            raise ValueError("no valid motion cue to fit from")
        return self.fit(np.concatenate(A), np.concatenate(O), np.concatenate(G))

    def log_ratio(self, agreement, inconsistent) -> np.ndarray:
        """(k,) float64 L = log P(ζ', o | ground) − log P(ζ', o | obstacle), clipped."""
        if not hasattr(self, "log_ratio_"):
            raise ValueError("MotionLikelihood is not fitted")
        ia, io = self._bins(agreement, inconsistent)
        return self.log_ratio_[ia, io]

    def save(self, path) -> None:
        np.savez(path, agreement_edges=np.asarray(self.agreement_edges, float), inconsistency_edges=np.asarray(self.inconsistency_edges, float),
                 alpha=self.alpha, max_abs=self.max_abs, log_ratio=self.log_ratio_, counts_ground=self.counts_ground_,
                 counts_obstacle=self.counts_obstacle_)

    @classmethod
    def load(cls, path) -> "MotionLikelihood":
        z = np.load(path)
        m = cls(tuple(z["agreement_edges"]), tuple(z["inconsistency_edges"]), float(z["alpha"]), float(z["max_abs"]))
        m.log_ratio_ = z["log_ratio"]
        m.counts_ground_ = z["counts_ground"]
        m.counts_obstacle_ = z["counts_obstacle"]
        return m
