"""Is the appearance sure?  Naive Bayes over texton distributions and the Shannon entropy of its posterior.

Ho et al. 2015 §IV: two classes split at a roughness threshold ε̂_th — class 1 "obstacle"
(roughness above the threshold), class 0 "no obstacle" — a Naive Bayes classifier
``p(C_k | q) ∝ p(C_k) Π_i p(q_i | C_k)`` (eq. 7) learned online, and the entropy
``H = -Σ_k p(C_k|q) log2 p(C_k|q)`` (eq. 8) in bits: 0 = sure, 1 = a coin toss.  High H means
"appearance unsure here": the loop trusts flow and relearns.

``kind="multinomial"``: the histogram is treated as ``n_patches`` independent texton draws
(``counts = q · n_patches``), per-class texton probabilities with Laplace/Lidstone smoothing
``alpha`` — the generative model the texton distribution itself assumes.
``kind="gaussian"``: one Gaussian per histogram bin and class, merged online (Chan et al.) with
``var_smoothing`` added to the variances (scikit-learn's GaussianNB).
``kind="binned"``: per feature and class a histogram density of ``n_bins`` equal-width bins between
the extremes of the first fit, Laplace-smoothed — what the paper's prtools ``naivebc`` does.

The implementation is our own (a few lines, exact save/load); tests check it against
scikit-learn's MultinomialNB / GaussianNB.
"""
from __future__ import annotations

import math

import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin

from ._io import load_npz, save_npz

__all__ = ["TextonNaiveBayes", "entropy_bits", "binary_entropy_bits", "otsu_threshold", "discounted_posterior"]

_LOG_HALF = np.full(2, np.log(0.5))
KINDS = ("multinomial", "gaussian", "binned")


def entropy_bits(proba: np.ndarray) -> np.ndarray:
    """Shannon entropy in bits of each row of a probability table (n, k) (0·log 0 = 0): (n,) float64."""
    P = np.asarray(proba, dtype=np.float64)
    if P.ndim == 1:
        P = P[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(P > 0, P * np.log2(np.where(P > 0, P, 1.0)), 0.0)
    return -t.sum(axis=1)


def binary_entropy_bits(p: float) -> float:
    """Entropy in bits of a two-class posterior (p, 1 - p) — the per-frame case, in scalar math."""
    p = float(p)
    if p <= 0.0 or p >= 1.0:
        return 0.0
    return -(p * math.log2(p) + (1.0 - p) * math.log2(1.0 - p))


def otsu_threshold(values: np.ndarray, n_bins: int = 256, log: bool = False, weights=None) -> float:
    """Threshold splitting 1-D values into two classes with maximal between-class variance (Otsu).

    ``log=True`` splits ``log(values)`` (positive values only) and returns the threshold in the
    original unit.  ``weights`` (same shape as ``values``) weight each value (default 1).  Used to
    set ε̂_th and the dense map's threshold from training data alone, without ground truth.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    wts = np.ones_like(v) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if wts.shape != v.shape:
        raise ValueError(f"weights shape {wts.shape} != values shape {v.shape}")
    ok = np.isfinite(v) & (wts > 0)
    if log:
        ok &= v > 0
    v, wts = v[ok], wts[ok]
    if log:
        v = np.log(v)
    if v.size < 2 or np.ptp(v) == 0:
        raise ValueError(f"need >= 2 distinct finite values for a threshold, got {v.size} values")
    hist, edges = np.histogram(v, bins=n_bins, weights=wts)
    centres = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(hist)
    w1 = w0[-1] - w0
    s0 = np.cumsum(hist * centres)
    m0 = s0 / np.where(w0 > 0, w0, 1)
    m1 = (s0[-1] - s0) / np.where(w1 > 0, w1, 1)
    between = w0 * w1 * (m0 - m1) ** 2
    between[(w0 <= 0) | (w1 <= 1e-12 * w0[-1])] = -1
    t = float(edges[int(np.argmax(between)) + 1])
    return float(np.exp(t)) if log else t


def discounted_posterior(proba: np.ndarray, familiar_fraction, prior=(0.5, 0.5)) -> np.ndarray:
    """Posterior of a classifier that only knows the *familiar* part of its input.

    With probability ``f`` (the fraction of the frame's patches that match a texton) the frame is
    the kind of input the classifier learned and its posterior applies; otherwise it is out of the
    learned domain and nothing is known beyond the prior::

        p(C | q) = f · p_NB(C | q) + (1 - f) · p(C)

    A frame of mostly unfamiliar texture thus gets a posterior near the prior — high entropy — even
    where the Naive Bayes alone would be confidently wrong (Ho et al. 2015 §IV: detect when the
    learned mapping receives different inputs).  The arg-max class never changes.

    proba : (n, 2); familiar_fraction : (n,) in [0, 1].  Returns (n, 2).
    """
    P = np.asarray(proba, dtype=np.float64)
    f = np.clip(np.asarray(familiar_fraction, dtype=np.float64).reshape(-1, 1), 0.0, 1.0)
    return f * P + (1.0 - f) * np.asarray(prior, dtype=np.float64)[None, :]


class TextonNaiveBayes(ClassifierMixin, BaseEstimator):
    """Two-class Naive Bayes on texton histograms, learned online.

    Parameters
    ----------
    kind : {"multinomial", "gaussian", "binned"}, default "multinomial"
    n_patches : float, default 100
        Multinomial: patches a histogram stands for (``counts = q · n_patches``).
    alpha : float, default 1.0
        Multinomial smoothing (pseudo-count per texton and class).
    var_smoothing : float, default 1e-9
        Gaussian: fraction of the largest bin variance (over all samples) added to all variances,
        as scikit-learn's GaussianNB.
    fit_prior : bool, default False
        Learn the class prior from the label counts; False = equal priors, which is how the paper
        scores its classifier ("without considering the class prior").
    n_bins : int, default 10
        Binned: bins per feature.
    tied_variance : bool, default False
        Gaussian: one variance per feature for both classes (the pooled within-class variance)
        instead of one per class.  On features that are uncorrelated within each class (see
        ``AppearanceSSL(nb_decorrelate=True)``) the classifier is then Fisher's linear
        discriminant: its log-odds are linear in the features, as the learner's class is.

    Attributes
    ----------
    classes_ : array([0, 1])       class_count_ : (2,) float64
    feature_count_ : (2, m) (multinomial)      theta_, var_ : (2, m) (gaussian)
    """

    def __init__(self, kind="multinomial", n_patches=100, alpha=1.0, var_smoothing=1e-9, fit_prior=False,
                 n_bins=10, tied_variance=False):
        self.kind = kind
        self.n_patches = n_patches
        self.alpha = alpha
        self.var_smoothing = var_smoothing
        self.fit_prior = fit_prior
        self.n_bins = n_bins
        self.tied_variance = tied_variance

    def _init(self, m):
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        self.classes_ = np.array([0, 1])
        self.n_features_in_ = m
        self.class_count_ = np.zeros(2)
        self.feature_count_ = np.zeros((2, m))
        self.theta_ = np.zeros((2, m))
        self.var_ = np.zeros((2, m))
        self._gauss_cache_n = None
        self.bin_lo_ = None                      # binned: per-feature bin range, fixed at the first fit
        self.bin_width_ = None
        self.bin_count_ = np.zeros((2, m, int(self.n_bins)))

    def _check_X(self, X):
        X = np.asarray(X, dtype=np.float64)
        if X.ndim == 1:
            X = X[None, :]
        if X.ndim != 2 or (hasattr(self, "n_features_in_") and X.shape[1] != self.n_features_in_):
            raise ValueError(f"X must be (n, {getattr(self, 'n_features_in_', 'm')}), got shape={X.shape}")
        return X

    def fit(self, X, y):
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2:
            raise ValueError(f"X must be (n, m), got shape={X.shape}")
        self._init(X.shape[1])        # a refit may see another number of features
        return self.partial_fit(X, y)

    def partial_fit(self, X, y, classes=None):
        """Add samples; ``y`` in {0, 1} (1 = obstacle).  ``classes`` accepted for scikit-learn
        compatibility and must be [0, 1] if given."""
        if classes is not None and list(np.asarray(classes)) != [0, 1]:
            raise ValueError(f"classes must be [0, 1], got {classes!r}")
        X = self._check_X(X)
        y = np.asarray(y).reshape(-1).astype(np.int64)
        if y.size != X.shape[0] or np.any((y != 0) & (y != 1)):
            raise ValueError(f"y must hold one label in {{0, 1}} per sample, got {np.unique(y)} for {X.shape[0]} samples")
        if not hasattr(self, "class_count_"):
            self._init(X.shape[1])
        self._gauss_cache_n = None
        if self.kind == "binned":
            if self.bin_lo_ is None:   # prtools' naivebc: equal-width bins between the data's extremes
                lo, hi = X.min(axis=0), X.max(axis=0)
                self.bin_lo_ = lo
                self.bin_width_ = np.maximum(hi - lo, 1e-12) / int(self.n_bins)
            b = self._bins(X)
            m = X.shape[1]
            for c in (0, 1):
                bc = b[y == c]
                if bc.size:
                    np.add.at(self.bin_count_[c], (np.broadcast_to(np.arange(m), bc.shape), bc), 1.0)
        if X.shape[0] == 1:   # the per-frame case: Welford's update of one class
            c = int(y[0])
            x = X[0]
            self.feature_count_[c] += x * float(self.n_patches)
            n = self.class_count_[c] + 1.0
            delta = x - self.theta_[c]
            self.theta_[c] += delta / n
            self.var_[c] += (delta * (x - self.theta_[c]) - self.var_[c]) / n
            self.class_count_[c] = n
            return self
        for c in (0, 1):
            Xc = X[y == c]
            n_new = Xc.shape[0]
            if n_new == 0:
                continue
            n_old = self.class_count_[c]
            self.feature_count_[c] += Xc.sum(axis=0) * float(self.n_patches)
            # Chan et al. parallel merge of mean and variance
            mu_new = Xc.mean(axis=0)
            var_new = Xc.var(axis=0)
            n = n_old + n_new
            delta = mu_new - self.theta_[c]
            m2 = self.var_[c] * n_old + var_new * n_new + delta ** 2 * n_old * n_new / n
            self.theta_[c] = self.theta_[c] + delta * n_new / n
            self.var_[c] = m2 / n
            self.class_count_[c] = n
        return self

    def _bins(self, X):
        return np.clip(((X - self.bin_lo_) / self.bin_width_).astype(np.int64), 0, int(self.n_bins) - 1)

    def _joint_log_likelihood(self, X):
        if not hasattr(self, "class_count_") or np.any(self.class_count_ == 0):
            raise ValueError("TextonNaiveBayes needs samples of both classes before it can predict")
        X = self._check_X(X)
        log_prior = np.log(self.class_count_ / self.class_count_.sum()) if self.fit_prior else _LOG_HALF
        if self.kind == "binned":
            p = (self.bin_count_ + float(self.alpha)) / (self.class_count_[:, None, None]
                                                         + float(self.alpha) * int(self.n_bins))
            logp = np.log(p)                                       # (2, m, n_bins)
            b = self._bins(X)                                      # (n, m)
            m = X.shape[1]
            return logp[:, np.arange(m)[None, :], b].sum(axis=2).T + log_prior
        if self.kind == "multinomial":
            fc = self.feature_count_ + float(self.alpha)
            log_theta = np.log(fc) - np.log(fc.sum(axis=1, keepdims=True))
            return (X * float(self.n_patches)) @ log_theta.T + log_prior
        if getattr(self, "_gauss_cache_n", None) != self.class_count_.sum():
            # as scikit-learn: var_smoothing times the largest per-bin variance of all data (pooled
            # from the class moments, so it stays exact online); cached until the next update
            n = self.class_count_[:, None]
            mu = (n * self.theta_).sum(0) / n.sum()
            total_var = (n * (self.var_ + self.theta_ ** 2)).sum(0) / n.sum() - mu ** 2
            var = self.var_
            if self.tied_variance:   # the pooled within-class variance, for both classes
                var = np.broadcast_to((n * self.var_).sum(0) / n.sum(), self.var_.shape)
            var = var + max(float(self.var_smoothing) * float(total_var.max()), 1e-300)
            self._gauss_inv_var = 1.0 / var
            self._gauss_const = -0.5 * np.sum(np.log(2 * np.pi * var), axis=1)
            self._gauss_cache_n = self.class_count_.sum()
        if X.shape[0] == 1:   # the per-frame case
            d = X[0] - self.theta_
            return (self._gauss_const - 0.5 * (d * d * self._gauss_inv_var).sum(axis=1) + log_prior)[None, :]
        d2 = (X * X) @ self._gauss_inv_var.T - 2.0 * X @ (self.theta_ * self._gauss_inv_var).T \
            + (self.theta_ ** 2 * self._gauss_inv_var).sum(axis=1)[None, :]
        return self._gauss_const[None, :] - 0.5 * d2 + log_prior

    def log_evidence(self, X) -> np.ndarray:
        """log p(q) under the model with equal class priors, (n,): how typical each histogram is of
        what the classifier learnt from, whatever its class."""
        return self.proba_and_log_evidence(X)[1]

    def proba_and_log_evidence(self, X) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict_proba` and :meth:`log_evidence` from one likelihood evaluation."""
        jll = self._joint_log_likelihood(X)
        m = jll.max(axis=1, keepdims=True)
        e = np.exp(jll - m)
        z = e.sum(axis=1, keepdims=True)
        ev = (m + np.log(z))[:, 0]
        if self.fit_prior:   # evidence with the equal prior, whatever the classifier uses
            lp = np.log(self.class_count_ / self.class_count_.sum())
            j0 = jll - lp + _LOG_HALF
            m0 = j0.max(axis=1)
            ev = m0 + np.log(np.exp(j0 - m0[:, None]).sum(axis=1))
        return e / z, ev

    def predict_proba(self, X) -> np.ndarray:
        """Posterior (n, 2): column 1 is p(obstacle | q)."""
        jll = self._joint_log_likelihood(X)
        jll -= jll.max(axis=1, keepdims=True)
        p = np.exp(jll)
        return p / p.sum(axis=1, keepdims=True)

    def predict(self, X) -> np.ndarray:
        return self.predict_proba(X).argmax(axis=1)

    def entropy_bits(self, X) -> np.ndarray:
        """Shannon entropy (bits) of the posterior for each row of X: (n,) in [0, 1]."""
        return entropy_bits(self.predict_proba(X))

    def save(self, path):
        return save_npz(path, "TextonNaiveBayes", self.get_params(),
                        {"class_count": self.class_count_, "feature_count": self.feature_count_,
                         "theta": self.theta_, "var": self.var_, "bin_count": self.bin_count_,
                         "bin_lo": self.bin_lo_, "bin_width": self.bin_width_}, {})

    @classmethod
    def load(cls, path) -> "TextonNaiveBayes":
        params, a, _ = load_npz(path, "TextonNaiveBayes")
        self = cls(**params)
        self._init(a["theta"].shape[1])
        self.class_count_, self.feature_count_ = a["class_count"], a["feature_count"]
        self.theta_, self.var_ = a["theta"], a["var"]
        self.bin_count_ = a["bin_count"]
        self.bin_lo_, self.bin_width_ = a.get("bin_lo"), a.get("bin_width")
        return self
