"""Gaussian statistics of superpixels: Kelly's hyperellipsoid merging metric, moment-matched merge,
Mahalanobis distances.

Kelly's merging metric (P. M. Kelly 1994, used by Low & Manzanera 2010 §IV-C). Two clusters
(μ_i, C_i), (μ_j, C_j); grow both hyperellipsoids ``{x : (x-μ)ᵀ C⁻¹ (x-μ) ≤ r²}`` with the same
r until they touch on the segment between the centres. With ``d = μ_j - μ_i`` and the Mahalanobis
lengths of ``d`` under each covariance

    a = sqrt(dᵀ C_i⁻¹ d),   b = sqrt(dᵀ C_j⁻¹ d),

the point ``μ_i + s·d`` is at Mahalanobis radius ``s·a`` from i and ``(1-s)·b`` from j; the two
radii are equal (= r) at ``s = b / (a + b)``, so

    r_ij = a·b / (a + b)          (r_ij = 0 when μ_i = μ_j).

It is symmetric, scale-free (invariant to any invertible affine map of the feature space), and
``r_ij ≤ R`` says exactly that the R-σ ellipsoids of the two clusters reach each other along the
centre line: the criterion the paper thresholds with R. We use this reading because it is the
one whose threshold has a geometric meaning (σ units) and it reduces to half the Euclidean
distance over σ for two equal isotropic clusters.

Moment-matched merge: the merged Gaussian has the pooled count, mean and ML covariance of the
union of the two pixel sets (``merge``), so merging region Gaussians equals taking the Gaussian of
all their pixels at once.

Covariances are stored unregularised (ML, ÷ count) and regularised only where inverted, by adding
``reg`` to the diagonal, so merges stay exact.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["GaussianSet", "merge", "kelly_distance", "pairwise_kelly", "whitening", "mahalanobis"]


@dataclass(frozen=True, eq=False)
class GaussianSet:
    """A set of n Gaussians in a d-dimensional feature space.

    Attributes
    ----------
    count : (n,) float64, number of pixels each Gaussian was estimated from.
    mean : (n, d) float64.
    cov : (n, d, d) float64, ML covariance (÷ count), unregularised.
    """

    count: np.ndarray
    mean: np.ndarray
    cov: np.ndarray

    def __post_init__(self):
        c = np.asarray(self.count, dtype=np.float64).reshape(-1)
        m = np.asarray(self.mean, dtype=np.float64)
        C = np.asarray(self.cov, dtype=np.float64)
        if m.ndim != 2 or C.shape != (m.shape[0], m.shape[1], m.shape[1]) or c.shape != (m.shape[0],):
            raise ValueError(f"GaussianSet needs count (n,), mean (n, d), cov (n, d, d); got {c.shape}, {m.shape}, {C.shape}")
        object.__setattr__(self, "count", c)
        object.__setattr__(self, "mean", m)
        object.__setattr__(self, "cov", C)

    @property
    def n(self) -> int:
        return self.mean.shape[0]

    @property
    def dim(self) -> int:
        return self.mean.shape[1]

    def take(self, idx) -> "GaussianSet":
        return GaussianSet(self.count[idx], self.mean[idx], self.cov[idx])

    @classmethod
    def empty(cls, dim: int) -> "GaussianSet":
        return cls(np.zeros(0), np.zeros((0, dim)), np.zeros((0, dim, dim)))

    @classmethod
    def concat(cls, sets) -> "GaussianSet":
        sets = list(sets)
        return cls(
            np.concatenate([s.count for s in sets]),
            np.concatenate([s.mean for s in sets]),
            np.concatenate([s.cov for s in sets]),
        )


def merge(count_a, mean_a, cov_a, count_b, mean_b, cov_b):
    """Moment-matched merge of two Gaussians: pooled count, mean and ML covariance.

    ``n = na + nb``, ``μ = (na μa + nb μb) / n``,
    ``C = (na (Ca + δa δaᵀ) + nb (Cb + δb δbᵀ)) / n`` with ``δ = μ· - μ``.
    Broadcasts over leading axes.
    """
    na = np.asarray(count_a, dtype=np.float64)
    nb = np.asarray(count_b, dtype=np.float64)
    n = na + nb
    if np.any(n <= 0):
        raise ValueError("merge needs a positive total count")
    wa = (na / n)[..., None]
    wb = (nb / n)[..., None]
    mu = wa * mean_a + wb * mean_b
    da = np.asarray(mean_a) - mu
    db = np.asarray(mean_b) - mu
    C = wa[..., None] * (cov_a + da[..., :, None] * da[..., None, :]) + wb[..., None] * (cov_b + db[..., :, None] * db[..., None, :])
    return n, mu, C


def whitening(cov: np.ndarray, reg: float) -> np.ndarray:
    """(…, d, d) matrices W with ``Wᵀ W = (C + reg·I)⁻¹`` (inverse Cholesky factors).

    ``‖W (x - μ)‖`` is then the Mahalanobis distance of x (paper eq. 2) under the regularised C.
    """
    C = np.asarray(cov, dtype=np.float64)
    d = C.shape[-1]
    if reg <= 0:
        raise ValueError(f"reg must be > 0 so every covariance is invertible, got {reg}")
    L = np.linalg.cholesky(C + reg * np.eye(d))
    # W = L⁻¹: (L⁻¹)ᵀ L⁻¹ = (L Lᵀ)⁻¹
    eye = np.broadcast_to(np.eye(d), C.shape)
    return np.linalg.solve(L, eye)


def mahalanobis(points: np.ndarray, mean: np.ndarray, W: np.ndarray, dtype=np.float64) -> np.ndarray:
    """(P, n) Mahalanobis distances of (P, d) points to n Gaussians given their whitenings W (n, d, d).

    Computed as ``‖W_n x - W_n μ_n‖`` with one (P, d) × (d, n·d) product, in ``dtype`` (float32
    halves the cost of classifying a frame; the distances are then good to ~1e-6 relative).
    """
    X = np.asarray(points, dtype=dtype)
    n, d, _ = W.shape
    if n == 0:
        return np.zeros((X.shape[0], 0))
    Wd = np.asarray(W, dtype=dtype)
    Wflat = Wd.reshape(n * d, d)  # rows: W_n's rows, Gaussian-major
    Y = (X @ Wflat.T).reshape(X.shape[0], n, d)
    Y -= np.einsum("nij,nj->ni", Wd, np.asarray(mean, dtype=dtype))[None]
    Y *= Y
    return np.sqrt(Y.sum(-1)).astype(np.float64)


def _kelly_from_lengths(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    s = a + b
    return np.where(s > 0, a * b / np.where(s > 0, s, 1.0), 0.0)


def kelly_distance(mean_i, cov_i, mean_j, cov_j, reg: float = 1e-9) -> float:
    """Kelly's merging metric r_ij = a·b / (a + b) between two Gaussians (see the module notes)."""
    d = np.asarray(mean_j, dtype=np.float64) - np.asarray(mean_i, dtype=np.float64)
    Wi = whitening(np.asarray(cov_i)[None], reg)[0]
    Wj = whitening(np.asarray(cov_j)[None], reg)[0]
    a = np.linalg.norm(Wi @ d)
    b = np.linalg.norm(Wj @ d)
    return float(_kelly_from_lengths(np.array(a), np.array(b)))


def pairwise_kelly(mean_a, W_a, mean_b, W_b) -> np.ndarray:
    """(na, nb) Kelly distances between two sets given means and whitenings (see ``whitening``)."""
    a = mahalanobis(mean_b, mean_a, W_a).T  # a[i, j] = ‖W_ai (μ_bj - μ_ai)‖
    b = mahalanobis(mean_a, mean_b, W_b)  # b[i, j] = ‖W_bj (μ_ai - μ_bj)‖
    return _kelly_from_lengths(a, b)
