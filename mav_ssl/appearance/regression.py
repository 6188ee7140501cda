"""Learners f(q) ≈ ε* from texton distributions q to the flow roughness ε* (Ho et al. 2015 eq. 6).

``LinearRoughnessRegressor``  ``f(q) = ρ·q + λ``, learned online, two solvers:

* ``solver="ridge"`` (default): ridge regression refitted on a bounded FIFO buffer of the last
  ``buffer_size`` samples from running sufficient statistics (ΣqqT, Σq, Σqy, Σy, Σy²: adding and
  evicting a sample is O(m²), the solve O(m³) with m = 30).  ``alpha="gcv"`` picks the penalty on
  every refit by generalised cross-validation over a log grid, using the eigen-decomposition of the
  centred Gram matrix (no data pass).  The intercept is not penalised.
* ``solver="rls"``: recursive least squares with forgetting factor ``forgetting``
  (``P ← (P - k xᵀP)/γ``) on ``x = [q, 1]``, prior ``P₀ = I/alpha``.

``KNNRoughnessRegressor``  k-nearest-neighbours on a bounded buffer (brute force, equal to
scikit-learn's KNeighborsRegressor), the paper's non-parametric alternative.  Not linear, so the
fast dense map does not apply to it (the sliding-window baseline does).

Both report their own held-out error as they learn, *prequentially*: every sample is predicted
before it is learned, so each error is on data the model has not seen (``heldout_rmse_``, over the
last ``error_window`` samples, and ``heldout_nrmse_`` = that divided by the range of all targets
seen, the paper's normalisation).
"""
from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin

from ._io import load_npz, save_npz

__all__ = ["LinearRoughnessRegressor", "KNNRoughnessRegressor", "make_regressor", "REGRESSORS"]

_GCV_ALPHAS = np.logspace(-6, 1, 29)


def _as_2d(X, n_features=None) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim == 1:
        X = X[None, :]
    if X.ndim != 2:
        raise ValueError(f"X must be (n_samples, n_features), got shape={X.shape}")
    if n_features is not None and X.shape[1] != n_features:
        raise ValueError(f"X has {X.shape[1]} features, this regressor was fitted with {n_features}")
    if not np.all(np.isfinite(X)):
        raise ValueError("X contains non-finite values")
    return X


def _as_y(y, n) -> np.ndarray:
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    if y.size != n:
        raise ValueError(f"y has {y.size} values for {n} samples")
    if not np.all(np.isfinite(y)):
        raise ValueError("y contains non-finite values")
    return y


def _fit_noise_model(pred: np.ndarray, abs_res: np.ndarray) -> tuple[float, float, float, float]:
    """Least-squares line ``|r| ≈ a + b·max(ε̂, 0)`` of the absolute residuals on the predictions,
    a floor of a quarter of the median |r| (so no sample gets an unbounded weight), and the scale
    that gives the buffer's weights a mean of 1.  Returns ``(a, b, floor, scale)``."""
    p = np.maximum(np.asarray(pred, dtype=np.float64), 0.0)
    r = np.asarray(abs_res, dtype=np.float64)
    (a, b), *_ = np.linalg.lstsq(np.c_[np.ones_like(p), p], r, rcond=None)
    floor = max(0.25 * float(np.median(r)), 1e-12)
    sigma = np.maximum(a + b * p, floor)
    return float(a), float(b), floor, float(1.0 / np.mean(1.0 / sigma))


class _HeldOutMixin:
    """Prequential (predict-then-learn) error bookkeeping."""

    def _reset_errors(self):
        self._err_pred = np.full(int(self.error_window), np.nan)
        self._err_true = np.full(int(self.error_window), np.nan)
        self._err_i = 0
        self.heldout_rmse_ = float("nan")
        self.heldout_nrmse_ = float("nan")
        self.n_heldout_ = 0
        self._y_lo, self._y_hi = np.inf, -np.inf
        self._sse = 0.0

    def _error_scalars(self) -> dict:
        return {"err_i": self._err_i, "n_heldout": self.n_heldout_, "heldout_rmse": self.heldout_rmse_,
                "heldout_nrmse": self.heldout_nrmse_, "y_lo": self._y_lo, "y_hi": self._y_hi}

    def _restore_errors(self, arrays: dict, sc: dict):
        self._err_pred, self._err_true = arrays["err_pred"], arrays["err_true"]
        self._err_i, self.n_heldout_ = int(sc["err_i"]), int(sc["n_heldout"])
        self.heldout_rmse_, self.heldout_nrmse_ = float(sc["heldout_rmse"]), float(sc["heldout_nrmse"])
        self._y_lo, self._y_hi = float(sc["y_lo"]), float(sc["y_hi"])
        ok = np.isfinite(self._err_pred)
        self._sse = float(np.sum((self._err_pred[ok] - self._err_true[ok]) ** 2))

    def _record(self, y_pred: float, y_true: float):
        """One prequential error; running sums over a ring of the last ``error_window`` (O(1))."""
        i = self._err_i % self._err_pred.size
        if self._err_i >= self._err_pred.size:
            self._sse -= (self._err_pred[i] - self._err_true[i]) ** 2
        self._err_pred[i] = y_pred
        self._err_true[i] = y_true
        self._sse += (y_pred - y_true) ** 2
        self._err_i += 1
        self.n_heldout_ += 1
        self._y_lo = min(self._y_lo, float(y_true))
        self._y_hi = max(self._y_hi, float(y_true))
        n = min(self._err_i, self._err_pred.size)
        self.heldout_rmse_ = float(np.sqrt(max(self._sse, 0.0) / n))
        rng_y = self._y_hi - self._y_lo
        self.heldout_nrmse_ = self.heldout_rmse_ / rng_y if rng_y > 0 else float("nan")


class LinearRoughnessRegressor(_HeldOutMixin, RegressorMixin, BaseEstimator):
    """Online linear regression ``ε̂ = coef_ · q + intercept_``.

    Parameters
    ----------
    solver : {"ridge", "rls"}, default "ridge"
    alpha : float or "gcv", default "gcv"
        Ridge penalty (ridge), or prior precision of the weights (rls; "gcv" means 1e-3 there).
    buffer_size : int, default 2000
        Samples the ridge solver keeps (oldest evicted first).
    forgetting : float, default 0.999
        RLS forgetting factor γ in (0, 1]; the effective memory is about 1/(1-γ) samples.
    error_window : int, default 200
        Samples over which the prequential held-out error is computed.
    gcv_every : int, default 25
        Online, the GCV penalty is re-chosen every this many samples (and on every ``fit``); the
        solves in between use the current ``alpha_`` (a GCV pass costs ~10 solves).
    noise_weighting : bool, default True
        Ridge solver: weight each sample by ``1 / σ(ε̂)``, the inverse of the mean absolute
        residual at its prediction, modelled as a line ``σ(ε̂) = a + b·max(ε̂, 0)`` (floored at a
        quarter of the median absolute residual) fitted on the buffer at every ``fit`` (a first,
        unweighted solve gives the residuals; then the weighted solve).  Samples added by
        ``partial_fit`` get the weight of their prediction under the current noise model.  Why:
        ε* is far noisier on tall obstacles than on flat ground (mean absolute residual on
        development flights ≈ 0.02 + 0.3·ε̂ px), so unweighted least squares is ruled by the
        tall-obstacle frames and ranks the small differences between flat ground and low
        obstacles (0.05 vs 0.10 px) poorly.  ``1/σ`` rather than the inverse variance ``1/σ²``:
        the linear model is not exact (the height within a texture is invisible to it) and
        ``1/σ²`` gave away too much on the tall-obstacle frames (chosen on development seeds 1, 2).

    Attributes
    ----------
    coef_ : (m,) float64     intercept_ : float     alpha_ : float (the penalty in use)
    n_features_in_ : int     n_samples_seen_ : int  heldout_rmse_, heldout_nrmse_ : float
    noise_ : (a, b, floor, scale) of the noise model, or None (weights ``scale / max(a + b·ε̂⁺, floor)``)
    """

    def __init__(self, solver="ridge", alpha="gcv", buffer_size=2000, forgetting=0.999, error_window=200,
                 gcv_every=25, noise_weighting=True):
        self.solver = solver
        self.alpha = alpha
        self.buffer_size = buffer_size
        self.forgetting = forgetting
        self.error_window = error_window
        self.gcv_every = gcv_every
        self.noise_weighting = noise_weighting

    # ---------------------------------------------------------------- state
    def _validate(self):
        if self.solver not in ("ridge", "rls"):
            raise ValueError(f"solver must be 'ridge' or 'rls', got {self.solver!r}")
        if not (self.alpha == "gcv" or (isinstance(self.alpha, (int, float)) and self.alpha >= 0)):
            raise ValueError(f"alpha must be a float >= 0 or 'gcv', got {self.alpha!r}")
        if self.solver == "rls" and not (0.0 < float(self.forgetting) <= 1.0):
            raise ValueError(f"forgetting={self.forgetting} should be in (0, 1].")
        if int(self.buffer_size) < 2:
            raise ValueError(f"buffer_size={self.buffer_size} should be >= 2.")

    def _init(self, m: int):
        self._validate()
        self.n_features_in_ = m
        self.n_samples_seen_ = 0
        self.coef_ = np.zeros(m)
        self.intercept_ = 0.0
        self.alpha_ = 1e-3 if self.alpha == "gcv" else float(self.alpha)
        if self.solver == "ridge":
            self._bufX = np.zeros((int(self.buffer_size), m))
            self._bufy = np.zeros(int(self.buffer_size))
            self._bufw = np.ones(int(self.buffer_size))
            self._n_buf = 0
            self._Sw = 0.0
            self._head = 0
            self._Sxx = np.zeros((m, m))
            self._Sx = np.zeros(m)
            self._Sxy = np.zeros(m)
            self._Sy = 0.0
            self._Syy = 0.0
        else:
            alpha = max(self.alpha_, 1e-12)
            self._w = np.zeros(m + 1)
            self._P = np.eye(m + 1) / alpha
        self.noise_ = None
        self._reset_errors()

    def _fitted(self) -> bool:
        return getattr(self, "n_samples_seen_", 0) > 0

    # ---------------------------------------------------------------- learning
    def fit(self, X, y):
        """Forget everything and learn from ``X`` (n, m), ``y`` (n,) (in order, as partial_fit);
        with ``noise_weighting``, fit the noise model on the residuals and solve again weighted."""
        X = _as_2d(X)
        y = _as_y(y, X.shape[0])
        self._init(X.shape[1])
        self._learn(X, y, record=False)
        if self.noise_weighting and self.solver == "ridge" and self._n_buf >= 4:
            order = self._buffer_order()
            Xb, yb = self._bufX[order].copy(), self._bufy[order].copy()
            pred = self.predict(Xb)
            noise = _fit_noise_model(pred, np.abs(yb - pred))
            n_seen = self.n_samples_seen_
            self._init(X.shape[1])
            self.noise_ = noise
            w = self._noise_weight(pred)
            for x, t, wi in zip(Xb, yb, w):
                self._buffer_add(x, t, wi)
            self._ridge_solve(select=True)
            self.n_samples_seen_ = max(n_seen, self._n_buf)
        return self

    def _noise_weight(self, pred):
        """Sample weight(s) at prediction(s) ``pred`` under the noise model (1 without one)."""
        if self.noise_ is None:
            return np.ones_like(np.asarray(pred, dtype=np.float64))
        a, b, floor, scale = self.noise_
        return scale / np.maximum(a + b * np.maximum(pred, 0.0), floor)

    def partial_fit(self, X, y):
        """Learn from more samples; each one is first predicted to score the held-out error."""
        X = _as_2d(X, getattr(self, "n_features_in_", None))
        if not hasattr(self, "n_features_in_"):
            self._init(X.shape[1])
        return self._learn(X, _as_y(y, X.shape[0]), record=True)

    def _learn(self, X, y, record: bool):
        if self.solver == "rls":
            for x, t in zip(X, y):
                if record and self._fitted():
                    self._record(float(self.coef_ @ x + self.intercept_), t)
                self._rls_step(x, t)
                self.n_samples_seen_ += 1
            return self
        for x, t in zip(X, y):
            w = 1.0
            if self._fitted() and (record or self.noise_ is not None):
                pred = float(self.coef_ @ x + self.intercept_)
                if record:
                    self._record(pred, t)
                w = float(self._noise_weight(pred))
            self._buffer_add(x, t, w)
            self.n_samples_seen_ += 1
            if record:
                self._ridge_solve(select=self.n_samples_seen_ % max(int(self.gcv_every), 1) == 0
                                  or self.n_samples_seen_ <= 3)
        if not record:
            self._ridge_solve(select=True)
        return self

    def _rls_step(self, x, t):
        g = float(self.forgetting)
        z = np.append(x, 1.0)
        Pz = self._P @ z
        k = Pz / (g + z @ Pz)
        self._w += k * (t - z @ self._w)
        self._P = (self._P - np.outer(k, Pz)) / g
        self._P = 0.5 * (self._P + self._P.T)  # keep it symmetric against round-off
        self.coef_ = self._w[:-1].copy()
        self.intercept_ = float(self._w[-1])

    def _buffer_order(self) -> np.ndarray:
        """Indices of the ring buffer's samples, oldest first."""
        return (self._head - self._n_buf + np.arange(self._n_buf)) % self._bufX.shape[0]

    def _buffer_add(self, x, t, w: float = 1.0):
        B = self._bufX.shape[0]
        if self._n_buf == B:  # evict the oldest
            xo, to, wo = self._bufX[self._head], self._bufy[self._head], self._bufw[self._head]
            self._Sw -= wo
            self._Sxx -= wo * np.outer(xo, xo)
            self._Sx -= wo * xo
            self._Sxy -= (wo * to) * xo
            self._Sy -= wo * to
            self._Syy -= wo * to * to
        else:
            self._n_buf += 1
        self._bufX[self._head] = x
        self._bufy[self._head] = t
        self._bufw[self._head] = w
        self._head = (self._head + 1) % B
        self._Sw += w
        self._Sxx += w * np.outer(x, x)
        self._Sx += w * x
        self._Sxy += (w * t) * x
        self._Sy += w * t
        self._Syy += w * t * t

    def _ridge_solve(self, select: bool = True):
        n = self._n_buf
        if n == 0:
            return
        sw = self._Sw                              # = n unweighted
        xm = self._Sx / sw
        ym = self._Sy / sw
        A = self._Sxx - sw * np.outer(xm, xm)     # (weighted) centred Gram matrix
        b = self._Sxy - (sw * ym) * xm
        if self.alpha == "gcv" and n > 2 and select:
            yy = self._Syy - sw * ym * ym
            evals, V = np.linalg.eigh(A)
            evals = np.maximum(evals, 0.0)
            c = V.T @ b
            a = _GCV_ALPHAS[:, None]
            B = c[None, :] / (evals[None, :] + a)                        # (n_alpha, m) in eigenbasis
            rss = np.maximum(yy - 2 * B @ c + (B * B) @ evals, 0.0)
            dof = (evals[None, :] / (evals[None, :] + a)).sum(axis=1) + 1.0   # +1: the intercept
            gcv = np.where(dof < n, n * rss / np.maximum(n - dof, 1e-12) ** 2, np.inf)
            j = int(np.argmin(gcv))
            self.alpha_ = float(_GCV_ALPHAS[j])
            beta = V @ B[j]
        else:
            A.flat[:: A.shape[0] + 1] += max(self.alpha_, 1e-12)
            beta = np.linalg.solve(A, b)
        self.coef_ = beta
        self.intercept_ = float(ym - xm @ beta)

    # ---------------------------------------------------------------- using it
    def predict(self, X) -> np.ndarray:
        """ε̂ for each row of ``X``: (n,) float64."""
        if not self._fitted():
            raise ValueError("this LinearRoughnessRegressor is not fitted yet")
        X = _as_2d(X, self.n_features_in_)
        return X @ self.coef_ + self.intercept_

    def texton_weights(self) -> np.ndarray:
        """ε̂ of a window made of a single texton k: ``coef_ + intercept_`` (a histogram sums to 1,
        so ``f(q) = Σ_k q_k · w_k``) — what the fast dense map averages."""
        if not self._fitted():
            raise ValueError("this LinearRoughnessRegressor is not fitted yet")
        return self.coef_ + self.intercept_

    # ---------------------------------------------------------------- persistence
    def save(self, path):
        if not self._fitted():
            raise ValueError("nothing to save: not fitted")
        arrays = {"coef": self.coef_, "err_pred": self._err_pred, "err_true": self._err_true}
        if self.solver == "ridge":
            order = self._buffer_order()
            arrays.update(bufX=self._bufX[order], bufy=self._bufy[order], bufw=self._bufw[order])
        else:
            arrays.update(w=self._w, P=self._P)
        if self.noise_ is not None:
            arrays["noise"] = np.asarray(self.noise_, dtype=np.float64)
        return save_npz(path, "LinearRoughnessRegressor", self.get_params(), arrays,
                        {"intercept": self.intercept_, "alpha": self.alpha_, "n_seen": self.n_samples_seen_,
                         **self._error_scalars()})

    @classmethod
    def load(cls, path) -> "LinearRoughnessRegressor":
        params, a, sc = load_npz(path, "LinearRoughnessRegressor")
        self = cls(**params)
        self._init(a["coef"].size)
        if self.solver == "ridge":
            w = a["bufw"] if "bufw" in a else np.ones(len(a["bufy"]))
            for x, t, wi in zip(a["bufX"], a["bufy"], w):
                self._buffer_add(x, t, float(wi))
        else:
            self._w, self._P = a["w"], a["P"]
        self.coef_ = a["coef"]
        self.intercept_ = float(sc["intercept"])
        self.alpha_ = float(sc["alpha"])
        self.noise_ = tuple(float(v) for v in a["noise"]) if "noise" in a else None
        self.n_samples_seen_ = int(sc["n_seen"])
        self._restore_errors(a, sc)
        return self


class KNNRoughnessRegressor(_HeldOutMixin, RegressorMixin, BaseEstimator):
    """k-nearest-neighbour regression on a bounded FIFO buffer of (q, ε*) samples.

    Parameters
    ----------
    n_neighbors : int, default 10
    weights : {"uniform", "distance"}, default "distance"
    buffer_size : int, default 2000
    error_window : int, default 200
    """

    def __init__(self, n_neighbors=10, weights="distance", buffer_size=2000, error_window=200):
        self.n_neighbors = n_neighbors
        self.weights = weights
        self.buffer_size = buffer_size
        self.error_window = error_window

    def _init(self, m):
        self.n_features_in_ = m
        self.n_samples_seen_ = 0
        self._X = np.zeros((0, m))
        self._y = np.zeros(0)
        self._reset_errors()

    def fit(self, X, y):
        X = _as_2d(X)
        self._init(X.shape[1])
        self._add(X, _as_y(y, X.shape[0]))
        return self

    def partial_fit(self, X, y):
        X = _as_2d(X, getattr(self, "n_features_in_", None))
        y = _as_y(y, X.shape[0])
        if not hasattr(self, "n_features_in_"):
            self._init(X.shape[1])
        for x, t in zip(X, y):
            if self.n_samples_seen_ > 0:
                self._record(float(self.predict(x[None])[0]), t)
            self._add(x[None], np.array([t]))
        return self

    def _add(self, X, y):
        B = int(self.buffer_size)
        self._X = np.concatenate([self._X, X])[-B:]
        self._y = np.concatenate([self._y, y])[-B:]
        self.n_samples_seen_ += X.shape[0]

    def predict(self, X) -> np.ndarray:
        """Mean (or inverse-distance weighted mean) ε* of the k nearest stored histograms.

        Brute force with one matrix product (the buffer is small): scikit-learn's
        KNeighborsRegressor gives the same answers (tested) at ~50x the cost per online call.
        """
        if getattr(self, "n_samples_seen_", 0) == 0:
            raise ValueError("this KNNRoughnessRegressor is not fitted yet")
        X = _as_2d(X, self.n_features_in_)
        B = self._X
        k = min(int(self.n_neighbors), B.shape[0])
        d2 = (X * X).sum(1)[:, None] - 2.0 * X @ B.T + (B * B).sum(1)[None, :]
        d2 = np.maximum(d2, 0.0)
        idx = np.argpartition(d2, k - 1, axis=1)[:, :k] if k < B.shape[0] else np.tile(np.arange(k), (len(X), 1))
        dk = np.sqrt(np.take_along_axis(d2, idx, axis=1))
        yk = self._y[idx]
        if self.weights == "uniform":
            return yk.mean(axis=1)
        # as scikit-learn: a query at distance 0 from stored samples gets their mean
        exact = dk == 0
        w = np.where(exact.any(axis=1, keepdims=True), exact.astype(float), 1.0 / np.where(exact, 1.0, dk))
        return (w * yk).sum(axis=1) / w.sum(axis=1)

    def save(self, path):
        return save_npz(path, "KNNRoughnessRegressor", self.get_params(),
                        {"X": self._X, "y": self._y, "err_pred": self._err_pred, "err_true": self._err_true},
                        {"n_seen": self.n_samples_seen_, **self._error_scalars()})

    @classmethod
    def load(cls, path) -> "KNNRoughnessRegressor":
        params, a, sc = load_npz(path, "KNNRoughnessRegressor")
        self = cls(**params)
        self._init(a["X"].shape[1])
        self._X, self._y = a["X"], a["y"]
        self.n_samples_seen_ = int(sc["n_seen"])
        self._restore_errors(a, sc)
        return self


REGRESSORS = {"linear": LinearRoughnessRegressor, "knn": KNNRoughnessRegressor}


def make_regressor(kind: str = "linear", **params):
    """``"linear"`` (ridge/RLS, see :class:`LinearRoughnessRegressor`) or ``"knn"``."""
    if kind not in REGRESSORS:
        raise ValueError(f"regressor kind must be one of {sorted(REGRESSORS)}, got {kind!r}")
    return REGRESSORS[kind](**params)
