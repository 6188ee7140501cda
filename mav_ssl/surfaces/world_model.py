"""The world model Γ = {μ(n), C(n), λ(n)} built by D-Fusion (Low & Manzanera 2010, §IV, §V-A).

D-Fusion, as implemented here: the labelled superpixel Gaussians are visited from the largest
region to the smallest; each joins the nearest model Gaussian *of the same label* by Kelly's
metric if ``r ≤ merge_radius`` (moment-matched merge), and the grown Gaussian then absorbs any
other same-label Gaussian now within R of it (so the result does not depend on which of two close
clusters was met first); otherwise it starts a new Gaussian. Afterwards only the Gaussians built
from the largest regions are kept: per label at most ``max_per_label`` by pixel count, and none
under ``min_count`` pixels. ``partial_fit`` runs the same step on new labelled regions against the
existing model: the paper's incremental update, and the entry point of the self-supervised update.

Labels: +1 = ground, -1 = obstacle (the paper's y ∈ {-1, +1}).

Classification (eqs. 2, 3, 5): a superpixel of mean μ_R gets the label of the nearest Gaussian by
Mahalanobis distance, λ_i, with confidence π_i = |min_obstacle D - min_ground D|.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .gaussians import GaussianSet, _kelly_from_lengths, mahalanobis, merge, whitening

__all__ = ["WorldModel", "Classification", "GROUND", "OBSTACLE"]

GROUND = 1
OBSTACLE = -1


@dataclass(frozen=True, eq=False)
class Classification:
    """Nearest-Gaussian classification of P superpixels.

    Attributes
    ----------
    label : (P,) int8, λ_i ∈ {-1, +1}; 0 where the model has no Gaussian at all.
    confidence : (P,) float64, π_i = |min D(obstacle) - min D(ground)| (0 if a label is missing).
    d_ground, d_obstacle : (P,) float64, min Mahalanobis distance to each label's Gaussians (inf if none).
    """

    label: np.ndarray
    confidence: np.ndarray
    d_ground: np.ndarray
    d_obstacle: np.ndarray


def _sqrt_lambda_max(cov: np.ndarray, reg: float) -> np.ndarray:
    """(n,) sqrt(largest eigenvalue of C + reg·I) of (n, d, d) covariances."""
    return np.sqrt(np.maximum(np.linalg.eigvalsh(cov)[:, -1], 0.0) + reg)


class WorldModel:
    """Population of labelled feature Gaussians, learned by D-Fusion (scikit-learn style).

    Parameters
    ----------
    merge_radius : R, Kelly-metric threshold for merging (σ units).
    reg : variance added to the diagonal of every covariance before inversion (feature units²).
    max_per_label : keep at most this many Gaussians per label (the largest by pixel count).
    min_count : drop Gaussians built from fewer pixels.
    """

    def __init__(self, merge_radius: float = 2.0, reg: float = 1e-3, max_per_label: int = 64, min_count: int = 100):
        self.merge_radius = merge_radius
        self.reg = reg
        self.max_per_label = max_per_label
        self.min_count = min_count

    # -- parameters / state ---------------------------------------------------------------
    def _check_params(self):
        if not (np.isfinite(self.merge_radius) and self.merge_radius >= 0):
            raise ValueError(f"merge_radius must be finite and >= 0, got {self.merge_radius}")
        if not (np.isfinite(self.reg) and self.reg > 0):
            raise ValueError(f"reg must be finite and > 0, got {self.reg}")
        if int(self.max_per_label) < 1:
            raise ValueError(f"max_per_label must be >= 1, got {self.max_per_label}")
        if self.min_count < 0:
            raise ValueError(f"min_count must be >= 0, got {self.min_count}")

    @property
    def n_gaussians(self) -> int:
        return 0 if not hasattr(self, "label_") else int(len(self.label_))

    def gaussians(self) -> GaussianSet:
        self._check_fitted()
        return GaussianSet(self.count_, self.mean_, self.cov_)

    def _check_fitted(self):
        if not hasattr(self, "label_"):
            raise ValueError("WorldModel is not fitted: call fit() or partial_fit() first")

    def _set_state(self, count, mean, cov, label):
        self.count_ = np.asarray(count, dtype=np.float64)
        self.mean_ = np.asarray(mean, dtype=np.float64)
        self.cov_ = np.asarray(cov, dtype=np.float64)
        self.label_ = np.asarray(label, dtype=np.int8)
        self.whitening_ = whitening(self.cov_, self.reg) if len(self.label_) else np.zeros((0,) + self.cov_.shape[1:])

    # -- learning -------------------------------------------------------------------------
    def fit(self, gaussians: GaussianSet, labels: np.ndarray) -> "WorldModel":
        """Build the model from scratch from labelled region Gaussians (D-Fusion)."""
        for attr in ("count_", "mean_", "cov_", "label_", "whitening_"):
            if hasattr(self, attr):
                delattr(self, attr)
        return self.partial_fit(gaussians, labels)

    def partial_fit(self, gaussians: GaussianSet, labels: np.ndarray) -> "WorldModel":
        """Fuse new labelled region Gaussians into the model (incremental D-Fusion), then prune.

        Parameters
        ----------
        gaussians : the regions' Gaussians (count, mean, ML covariance).
        labels : (n,) int, +1 ground / -1 obstacle per region.
        """
        self._check_params()
        labels = np.asarray(labels).reshape(-1)
        if labels.shape[0] != gaussians.n:
            raise ValueError(f"got {gaussians.n} Gaussians and {labels.shape[0]} labels")
        if not np.all(np.isin(labels, (GROUND, OBSTACLE))):
            raise ValueError(f"labels must be +1 (ground) or -1 (obstacle), got {np.unique(labels)}")
        d = gaussians.dim
        if hasattr(self, "label_") and self.mean_.shape[1] != d:
            raise ValueError(f"feature dimension {d} differs from the model's {self.mean_.shape[1]}")
        keep = gaussians.count > 0
        gaussians, labels = gaussians.take(keep), labels[keep]
        R = float(self.merge_radius)

        # working buffers, one per label (merges never cross labels), with spare capacity
        # (appending one Gaussian must not copy the model); `seq` is the creation order, which
        # fixes the order of the result
        n0 = self.n_gaussians
        W_new = whitening(gaussians.cov, self.reg) if gaussians.n else np.zeros((0, d, d))
        # sqrt of the largest eigenvalue of each regularised covariance: ‖x‖ / smax ≤ ‖W x‖, a cheap
        # lower bound on the Mahalanobis length that rules most candidates out before their d×d
        # whitenings are touched
        smax_new = _sqrt_lambda_max(gaussians.cov, self.reg) if gaussians.n else np.zeros(0)
        bufs = {}
        for lg in (GROUND, OBSTACLE):
            old = np.flatnonzero(self.label_ == lg) if n0 else np.zeros(0, int)
            cap = old.size + int(np.count_nonzero(labels == lg))
            b = dict(cnt=np.zeros(cap), mu=np.zeros((cap, d)), C=np.zeros((cap, d, d)), W=np.zeros((cap, d, d)),
                     smax=np.ones(cap), seq=np.zeros(cap, np.int64), alive=np.zeros(cap, bool), used=old.size, dead=0)
            if old.size:
                b["cnt"][: old.size], b["mu"][: old.size], b["C"][: old.size] = self.count_[old], self.mean_[old], self.cov_[old]
                b["W"][: old.size], b["seq"][: old.size], b["alive"][: old.size] = self.whitening_[old], old, True
                b["smax"][: old.size] = _sqrt_lambda_max(self.cov_[old], self.reg)
            bufs[lg] = b
        seq = n0
        _DEAD = 1e150  # the mean of a merged-away Gaussian: its distance bound is then never <= R

        def nearest(b, k_mu, k_W, k_smax, exclude=-1):
            """(index, Kelly distance) of the nearest live Gaussian of buffer b if it is <= R, else (-1, inf)."""
            m = b["used"]
            diff = k_mu[None, :] - b["mu"][:m]  # (m, d)
            bb = np.sqrt(((diff @ k_W.T) ** 2).sum(1))  # under the new Gaussian's C: one (m, d)(d, d) product
            # r = ab/(a+b) grows with a, and a >= ‖d‖/smax_m: only the candidates whose bound is
            # <= R can merge, the others need no gather of their d×d whitening
            bound = _kelly_from_lengths(np.sqrt((diff**2).sum(1)) / b["smax"][:m], bb)
            if exclude >= 0:
                bound[exclude] = np.inf
            near = np.flatnonzero(bound <= R)
            if near.size == 0:
                return -1, np.inf
            a = np.sqrt((np.einsum("mij,mj->mi", b["W"][near], diff[near]) ** 2).sum(1))  # under each candidate's C
            r = _kelly_from_lengths(a, bb[near])
            j = int(np.argmin(r))
            return (int(near[j]), float(r[j])) if r[j] <= R else (-1, np.inf)

        def set_whitening(b, k):
            b["W"][k] = whitening(b["C"][k][None], self.reg)[0]
            b["smax"][k] = _sqrt_lambda_max(b["C"][k][None], self.reg)[0]

        order = np.argsort(-gaussians.count, kind="stable")
        for g in order:
            b = bufs[int(labels[g])]
            k, _ = nearest(b, gaussians.mean[g], W_new[g], smax_new[g])
            if k >= 0:
                b["cnt"][k], b["mu"][k], b["C"][k] = merge(b["cnt"][k], b["mu"][k], b["C"][k],
                                                           gaussians.count[g], gaussians.mean[g], gaussians.cov[g])
                set_whitening(b, k)
                # cascade: the grown Gaussian absorbs same-label Gaussians now within R of it
                while True:
                    o, _ = nearest(b, b["mu"][k], b["W"][k], b["smax"][k], exclude=k)
                    if o < 0:
                        break
                    b["cnt"][k], b["mu"][k], b["C"][k] = merge(b["cnt"][k], b["mu"][k], b["C"][k], b["cnt"][o], b["mu"][o], b["C"][o])
                    set_whitening(b, k)
                    b["alive"][o] = False
                    b["mu"][o] = _DEAD
                    b["dead"] += 1
                if b["dead"] > 16 and 2 * b["dead"] > b["used"]:  # mostly dead: compact, order kept
                    live = np.flatnonzero(b["alive"][: b["used"]])
                    for key in ("cnt", "mu", "C", "W", "smax", "seq", "alive"):
                        b[key][: live.size] = b[key][live]
                    b["used"], b["dead"] = live.size, 0
            else:
                u = b["used"]
                b["cnt"][u], b["mu"][u], b["C"][u], b["W"][u] = gaussians.count[g], gaussians.mean[g], gaussians.cov[g], W_new[g]
                b["smax"][u], b["seq"][u], b["alive"][u] = smax_new[g], seq, True
                b["used"] = u + 1
                seq += 1

        parts = {key: [] for key in ("cnt", "mu", "C", "W", "seq", "lab")}
        for lg, b in bufs.items():
            live = np.flatnonzero(b["alive"][: b["used"]])
            for key in ("cnt", "mu", "C", "W", "seq"):
                parts[key].append(b[key][live])
            parts["lab"].append(np.full(live.size, lg, np.int8))
        cat = {key: np.concatenate(v) for key, v in parts.items()}
        srt = np.argsort(cat["seq"], kind="stable")
        cnt, mu, C, W, lab = (cat[key][srt] for key in ("cnt", "mu", "C", "W", "lab"))
        idx = self._prune(cnt, lab, np.arange(cnt.size))
        self.count_, self.mean_, self.cov_, self.label_ = cnt[idx], mu[idx], C[idx], lab[idx]
        self.whitening_ = W[idx]
        return self

    def pruned(self, max_per_label: int) -> "WorldModel":
        """A copy keeping, per label, the ``max_per_label`` Gaussians of largest count (as if fitted
        with that ``max_per_label``: pruning is the last step of D-Fusion)."""
        self._check_fitted()
        m = WorldModel(merge_radius=self.merge_radius, reg=self.reg, max_per_label=max_per_label, min_count=self.min_count)
        m._check_params()
        idx = m._prune(self.count_, self.label_, np.arange(self.n_gaussians))
        m.count_, m.mean_, m.cov_, m.label_ = self.count_[idx], self.mean_[idx], self.cov_[idx], self.label_[idx]
        m.whitening_ = self.whitening_[idx]
        return m

    def _prune(self, counts, labels, idx):
        """Keep the Gaussians from the largest regions: per label the top ``max_per_label`` by count, >= min_count."""
        keep = []
        for lg in (GROUND, OBSTACLE):
            sel = np.flatnonzero((labels == lg) & (counts >= self.min_count))
            sel = sel[np.argsort(-counts[sel], kind="stable")][: int(self.max_per_label)]
            keep.append(sel)
        k = np.sort(np.concatenate(keep))
        return idx[k]

    # -- inference ------------------------------------------------------------------------
    def distances(self, means: np.ndarray) -> np.ndarray:
        """(P, N) Mahalanobis distances (eq. 2) of P region means to the model's N Gaussians."""
        self._check_fitted()
        X = np.asarray(means, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.mean_.shape[1]:
            raise ValueError(f"means must be (P, {self.mean_.shape[1]}), got {X.shape}")
        # float32: a frame's classification needs no more (region means are float32 sums anyway)
        return mahalanobis(X, self.mean_, self.whitening_, dtype=np.float32)

    def classify(self, means: np.ndarray) -> Classification:
        """Nearest-Gaussian label λ_i (eq. 3) and confidence π_i (eq. 5) of P region means."""
        P = np.asarray(means).shape[0]
        if not hasattr(self, "label_") or self.n_gaussians == 0:
            inf = np.full(P, np.inf)
            return Classification(np.zeros(P, np.int8), np.zeros(P), inf, inf.copy())
        D = self.distances(means)
        g = self.label_ == GROUND
        dg = D[:, g].min(1) if g.any() else np.full(P, np.inf)
        do = D[:, ~g].min(1) if (~g).any() else np.full(P, np.inf)
        label = np.where(dg <= do, GROUND, OBSTACLE).astype(np.int8)
        both = np.isfinite(dg) & np.isfinite(do)
        conf = np.where(both, np.abs(np.where(both, do - dg, 0.0)), 0.0)
        return Classification(label, conf, dg, do)

    # -- persistence ----------------------------------------------------------------------
    def save(self, path) -> None:
        """Write the parameters and learned Gaussians to an ``.npz`` file."""
        self._check_fitted()
        params = dict(merge_radius=self.merge_radius, reg=self.reg, max_per_label=int(self.max_per_label), min_count=self.min_count)
        np.savez(Path(path), params=json.dumps(params), count=self.count_, mean=self.mean_, cov=self.cov_, label=self.label_)

    @classmethod
    def load(cls, path) -> "WorldModel":
        """Read a model written by :meth:`save`."""
        with np.load(Path(path), allow_pickle=False) as z:
            params = json.loads(str(z["params"]))
            m = cls(**params)
            m._check_params()
            m._set_state(z["count"], z["mean"], z["cov"], z["label"])
        return m
