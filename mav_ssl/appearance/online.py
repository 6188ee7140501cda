"""Self-supervised learning of obstacle appearance in flight: flow teaches, appearance takes over.

:class:`AppearanceSSL` runs once per frame.  What is learned when:

1. **Dictionary phase.**  Every frame's random patches update the texton dictionary until it
   converges and freezes.  Frames whose flow is trustworthy are already stored (their raw patches
   and ε*), not yet learned from.
2. **Regression phase.**  When the dictionary freezes — or whenever its ``version_`` differs from
   the one the learners were fitted with (e.g. after ``unfreeze`` in a new environment) — the stored
   histograms are *recomputed from the stored raw patches* with the current dictionary and the
   learner, the thresholds and the Naive Bayes are refitted on them.  That is how a changed
   dictionary is handled: no training pair made with an old dictionary survives.  From then on each
   trustworthy frame is learned online (``partial_fit``); the buffer keeps the latest
   ``buffer_frames``.  With ``concurrent=True`` the regression starts before the dictionary has
   frozen (paper footnote 1): everything is refitted from the buffer every ``refit_every``
   trustworthy frames while the dictionary keeps changing (``AppearanceEstimate.stale`` says when
   it moved since).

A frame is *trustworthy* (it trains) when its ``FlowFit`` is valid, it moved enough for ε* to mean
something (``mean_flow_px >= min_flow_px``) and has at least ``min_inliers`` inliers; the learners
never see anything else.  Training patches come from the whole image (``train_window_px=None``),
the field of view ε* is measured over; estimates use the dictionary's window (the central
160 × 120 by default, where the vehicle would land) or any window asked for.

Uncertainty (§IV of the paper).  Two classes split at ε̂_th: "obstacle" (ε̂ > ε̂_th) and "no
obstacle".  ``threshold="otsu"``: ε̂_th is Otsu's split of the learner's ε̂ over the stored
training frames (the paper thresholds ε̂; Otsu puts the split in the valley between the two
populations), re-estimated on every refit; or a number.  ``nb_labels="prediction"`` labels the
training frames by ε̂ as the paper does, ``"flow"`` by their ε*.  The Naive Bayes posterior is
discounted by the fraction of the window's patches that match a texton
(:func:`~mav_ssl.appearance.uncertainty.discounted_posterior`): the entropy H (bits) of that posterior
is high where appearance is unsure — ambiguous *or* unfamiliar — and the caller should then rely on
flow; the learners keep learning from every trustworthy frame, so they adapt.

The dense map (:meth:`AppearanceSSL.roughness_map`) is thresholded at the same ε̂_th
(:meth:`AppearanceSSL.obstacle_mask`): a 50 × 50 window is "obstacle" when its ε̂ would make a
whole view one.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._io import load_npz, save_npz
from .dense_map import RoughnessMap, roughness_map, sliding_window_map
from .patches import PatchSet
from .regression import KNNRoughnessRegressor, LinearRoughnessRegressor
from .textons import TextonDictionary, texton_histogram
from .uncertainty import TextonNaiveBayes, binary_entropy_bits, otsu_threshold

__all__ = ["AppearanceSSL", "AppearanceEstimate", "TrainingGate", "training_gate", "default_dictionary"]

TARGETS = ("roughness_px", "roughness_rel")


NOVELTY_QUANTILE = 0.99   # of the default dictionary


def default_dictionary(rng=None) -> TextonDictionary:
    """The texton dictionary AppearanceSSL uses unless given one: colour (YUV) textons that keep
    the patch's brightness and chroma as absolute features beside the normalised luma pattern,
    6 × 6 px patches of the half-resolution image.  Weights chosen on development flights of
    ``mav-ssl eval appearance`` (another seed than the reported one; docs/appearance.md)."""
    return TextonDictionary(color="yuv", chroma_scale=4.0, brightness_scale=3.0, pyramid_level=1,
                            novelty_quantile=NOVELTY_QUANTILE, rng=rng)


@dataclass(frozen=True)
class TrainingGate:
    """Whether a frame's flow may teach the appearance, and the label it gives."""

    ok: bool
    target: float
    reason: str = ""


def training_gate(flow_fit, target: str = "roughness_px", min_flow_px: float = 1.0,
                  min_inliers: int = 0) -> TrainingGate:
    """Decide if ``flow_fit`` (a ``mav_ssl.flow.FlowFit`` or None) is a trustworthy label."""
    if flow_fit is None:
        return TrainingGate(False, float("nan"), "no flow")
    if not getattr(flow_fit, "valid", False):
        return TrainingGate(False, float("nan"), f"flow invalid: {getattr(flow_fit, 'reason', '')}")
    mf = float(getattr(flow_fit, "mean_flow_px", float("nan")))
    if not np.isfinite(mf) or mf < min_flow_px:
        return TrainingGate(False, float("nan"), f"too little motion ({mf:.2f} px/frame < {min_flow_px})")
    if int(getattr(flow_fit, "n_inliers", 0)) < min_inliers:
        return TrainingGate(False, float("nan"), f"too few inliers ({flow_fit.n_inliers} < {min_inliers})")
    y = float(getattr(flow_fit, target))
    if not np.isfinite(y):
        return TrainingGate(False, float("nan"), f"{target} not finite")
    return TrainingGate(True, y)


@dataclass(frozen=True, eq=False)
class AppearanceEstimate:
    """What appearance says about one frame (one window of it).

    Attributes
    ----------
    roughness : ε̂ (the learner's target unit; px/frame for "roughness_px"), NaN until learned.
    p_obstacle : posterior of ε̂ > ε̂_th (Naive Bayes, discounted for unfamiliar patches); NaN until
        both classes were seen.
    entropy_bits : Shannon entropy of that posterior (0 sure .. 1 unsure); NaN likewise.
    entropy_nb_bits : entropy of the plain Naive Bayes posterior (no discount), for diagnosis.
    histogram : (K,) texton distribution of the window (empty before the dictionary exists).
    familiar_fraction : fraction of the window's patches within ``novelty_d2_`` of a texton.
    trained : this frame taught the learners; train_reason says why not otherwise.
    phase : "dictionary" (learners not fitted yet) or "regression".
    stale : the dictionary changed since the learners were last fitted (concurrent mode only).
    dictionary_version : the dictionary's ``version_`` used for ``histogram``.
    n_train : trustworthy frames stored.
    valid : an ε̂ is available; reason says why not otherwise.
    """

    roughness: float
    p_obstacle: float
    entropy_bits: float
    entropy_nb_bits: float
    histogram: np.ndarray
    familiar_fraction: float
    trained: bool
    train_reason: str
    phase: str
    stale: bool
    dictionary_version: int
    n_train: int
    valid: bool
    reason: str = ""


def _histogram_and_familiarity(D: TextonDictionary, patches: PatchSet) -> tuple[np.ndarray, float]:
    labels, d2 = D.label_patches(patches, return_d2=True)
    return texton_histogram(labels, int(D.n_textons)), float(np.mean(d2 <= D.novelty_d2_))


def _grid_histogram_and_familiarity(D: TextonDictionary, grid, window_px, familiarity: bool = True):
    """Texton distribution and familiar fraction (None unless ``familiarity``) of the grid
    patches inside ``window_px``."""
    rows, cols = grid.window_cells(window_px)
    labels = grid.labels[rows, cols]
    if labels.size == 0:
        raise ValueError(f"no grid patch lies inside the window {window_px}")
    h = texton_histogram(labels.ravel(), int(D.n_textons))
    return h, (float(np.mean(grid.d2[rows, cols] <= D.novelty_d2_)) if familiarity else None)


class _Buffer:
    """FIFO of trustworthy frames: raw patches (to recompute histograms), histogram, ε*."""

    def __init__(self, capacity: int):
        if int(capacity) < 1:
            raise ValueError(f"buffer_frames={capacity} should be >= 1.")
        self.capacity = int(capacity)
        self.luma: list[np.ndarray] = []     # (d, n) uint8 — exact: grey levels are integers
        self.extra: list[np.ndarray] = []    # (2 or 4, n) float32: mean, contrast (, chroma) rows
        self.hist: list[np.ndarray | None] = []
        self.version: list[int] = []         # dictionary version each histogram was made with
        self.y: list[float] = []

    def __len__(self):
        return len(self.y)

    def add(self, patches: PatchSet, hist, y: float, version: int = -1):
        d = patches.patch_px ** 2
        self.luma.append(patches.data[:d].astype(np.uint8))
        self.extra.append(patches.data[d:].copy())
        self.hist.append(hist)
        self.version.append(int(version) if hist is not None else -1)
        self.y.append(float(y))
        if len(self.y) > self.capacity:
            for lst in (self.luma, self.extra, self.hist, self.version, self.y):
                del lst[0]

    def all_patches(self, patch_px: int, idx=None) -> PatchSet:
        idx = range(len(self.y)) if idx is None else idx
        return PatchSet(np.concatenate([np.concatenate([self.luma[i].astype(np.float32), self.extra[i]], axis=0)
                                        for i in idx], axis=1), patch_px)


class AppearanceSSL:
    """Online self-supervised appearance model (see the module docstring).

    Parameters
    ----------
    dictionary : TextonDictionary or None (default :func:`default_dictionary`)
    regressor : learner with partial_fit/fit/predict or None (default LinearRoughnessRegressor())
    classifier : TextonNaiveBayes or None (default ``TextonNaiveBayes(kind="gaussian",
        var_smoothing=1e-9, tied_variance=True)``: Gaussian, one variance per feature for both
        classes; on the decorrelated features of ``nb_decorrelate`` that is Fisher's linear
        discriminant, whose log-odds are linear in the histogram as the learner's class is)
    target : "roughness_px" (ε*, px/frame, the paper's) or "roughness_rel" (ε* / mean flow)
    min_flow_px : float, default 1.0 — least mean flow (px/frame) of a training frame
    min_inliers : int, default 0
    threshold : "otsu" or float — ε̂_th of the Naive Bayes classes (target units)
    nb_labels : "prediction" (paper) or "flow"
    discount_unfamiliar : bool, default True — discount the posterior by the familiar fraction of
        the patches times the frame's familiarity (:meth:`frame_familiarity`)
    evidence_alpha : float, default 0.01 — frame familiarity: histograms less typical than this
        fraction of the training frames count as partly unfamiliar (0 = off)
    nb_groups : int or None, default None — the Naive Bayes sees the texton distribution coarsened
        to this many groups of textons of similar learnt roughness weight (quantile bins of the
        linear learner's per-texton weights, re-derived at every class refit); None = all K bins,
        as the paper.  Grouping helped the per-class-variance classifier on plain bins (development
        seed 7: disagreement with the learner's class 0.078 → 0.040); with decorrelated features
        and tied variances all 30 bins do better (0.019 vs 0.027 with 6 groups on seeds 1, 2, 3, 7).
    nb_decorrelate : bool, default True — the Naive Bayes sees those group masses (or bins) in the
        eigenbasis of their pooled within-class covariance, re-derived at every class refit.  The
        masses sum to one, so they are anti-correlated within a class, against the independence
        the classifier assumes; in that basis they are uncorrelated given the class (for Gaussian
        classes of one shared covariance the naive assumption is then exact), and the null
        direction of the sum-to-one constraint is dropped.  On four development seeds (1, 2, 3, 7,
        the learner's buffer and held-out passes) the disagreement with the learner's class fell
        from 0.060 to 0.046 on average with 6 groups and per-class variances, and to 0.019 with
        all 30 bins and tied variances (the default classifier), against 0.069 for plain bins.
    buffer_frames : int, default 4000
    refit_every : int, default 50 — trustworthy frames between threshold / Naive Bayes refits
    min_train : int, default 20 — stored frames needed before the first fit
    concurrent : bool, default False
    train_window_px : (w, h) or None, default None (whole image)
    histogram_stride_px : int or None, default 4
        How a window's texton distribution is measured.  An int: from *every* patch on a grid of
        this step (pixels of the dictionary's pyramid level; 4 with the default dictionary is an
        8 px step, ~1100 patches over a 320 × 240 frame, ~270 in the central window), labelled once
        per frame.  None: from the dictionary's ``n_patches`` random patches, as the paper.  The
        grid removes the sampling noise of 100 patches over 30 bins (on ``eval appearance`` it
        lowers the held-out error by about a fifth).  Step 3 (~2000 patches) was a little more
        accurate on the development flights but costs 0.1 ms more, over the 1.5 ms budget of the
        textons stage.  The buffer still keeps ``n_patches`` random raw patches per frame (random
        columns of the grid): after the dictionary changes, the stored histograms are recomputed
        from those.
    map_window_px, map_stride_px : dense map window (full-resolution px, default 50 as the paper) and
        grid step (px of the dictionary's pyramid level, default 3: with the default dictionary a
        50 × 50 window then averages 7 × 7 = 49 patches — the paper's 50 — and the map has a 6 px step)
    rng : seed or Generator for the default dictionary
    """

    def __init__(self, dictionary=None, regressor=None, classifier=None, target="roughness_px",
                 min_flow_px=1.0, min_inliers=0, threshold="otsu", nb_labels="prediction",
                 discount_unfamiliar=True, evidence_alpha=0.01, nb_groups=None, nb_decorrelate=True, buffer_frames=4000, refit_every=50, min_train=20,
                 concurrent=False, train_window_px=None, histogram_stride_px=4, map_window_px=50, map_stride_px=3,
                 rng=None):
        if target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
        if nb_labels not in ("flow", "prediction"):
            raise ValueError(f"nb_labels must be 'flow' or 'prediction', got {nb_labels!r}")
        if not (threshold == "otsu" or isinstance(threshold, (int, float))):
            raise ValueError(f"threshold must be 'otsu' or a number, got {threshold!r}")
        self.dictionary = dictionary if dictionary is not None else default_dictionary(rng)
        self.regressor = regressor if regressor is not None else LinearRoughnessRegressor()
        self.classifier = (classifier if classifier is not None
                           else TextonNaiveBayes(kind="gaussian", var_smoothing=1e-9, tied_variance=True))
        self.target = target
        self.min_flow_px = float(min_flow_px)
        self.min_inliers = int(min_inliers)
        self.threshold = threshold
        self.nb_labels = nb_labels
        self.discount_unfamiliar = bool(discount_unfamiliar)
        self.evidence_alpha = float(evidence_alpha)
        if nb_groups is not None and int(nb_groups) < 2:
            raise ValueError(f"nb_groups must be None or >= 2, got {nb_groups!r}")
        self.nb_groups = nb_groups
        self.nb_decorrelate = bool(nb_decorrelate)
        self.refit_every = int(refit_every)
        self.min_train = int(min_train)
        self.concurrent = bool(concurrent)
        self.train_window_px = train_window_px
        if histogram_stride_px is not None and int(histogram_stride_px) < 1:
            raise ValueError(f"histogram_stride_px must be a positive int or None, got {histogram_stride_px!r}")
        self.histogram_stride_px = histogram_stride_px
        self.map_window_px = int(map_window_px)
        self.map_stride_px = int(map_stride_px)
        self._buf = _Buffer(buffer_frames)
        self._fit_version = -1          # dictionary version the learners were fitted with
        self._since_refit = 0
        self.threshold_ = float(threshold) if threshold != "otsu" else float("nan")
        self.learning_ = True           # False: estimate only (e.g. while testing)

    # ------------------------------------------------------------------ state
    @property
    def fitted(self) -> bool:
        return self._fit_version >= 0

    @property
    def n_train(self) -> int:
        return len(self._buf)

    def _nb_ready(self) -> bool:
        cc = getattr(self.classifier, "class_count_", None)
        return cc is not None and bool(np.all(cc > 0))

    # ------------------------------------------------------------------ per frame
    def update(self, image: np.ndarray, flow_fit=None) -> AppearanceEstimate:
        """Learn from this frame if its flow is trustworthy (and ``learning_``), then estimate
        (dictionary window)."""
        D = self.dictionary
        gate = training_gate(flow_fit, self.target, self.min_flow_px, self.min_inliers)
        trained = False
        train_reason = gate.reason
        if not (self.learning_ or hasattr(D, "textons_")):
            return self._estimate(None, False, "learning off")
        channels = D.channels(image)   # once per frame: colour conversion and pyramid level
        # one extraction for both patch sets: training (the flow's field of view, so that q and ε*
        # describe the same area) and estimate (the dictionary's window)
        dense = self.histogram_stride_px is not None
        gp = D.grid_patches(channels, int(self.histogram_stride_px)) if dense else None
        window = None
        if dense and self.train_window_px is None:
            # the training patches: random columns of the grid already extracted (one gather less)
            patches = D.random_columns(gp[0]) if self.learning_ else None
        else:
            ys1, xs1 = (D.random_positions(channels, window_px=self.train_window_px) if self.learning_
                        else (np.zeros(0, np.intp), np.zeros(0, np.intp)))
            ys2, xs2 = (np.zeros(0, np.intp), np.zeros(0, np.intp)) if dense else D.random_positions(channels)
            both = D.extract(channels, np.r_[ys1, ys2], np.r_[xs1, xs2])
            n1 = ys1.size
            window = both.take(slice(n1, None))
            patches = both.take(slice(0, n1))
        grid = None
        if self.learning_:
            if not getattr(D, "frozen_", False):
                D.partial_fit_patches(patches)
            h_train = None
            if hasattr(D, "textons_"):
                if dense:   # labelled after the update: the labels of the current dictionary
                    grid = D.label_grid(channels, int(self.histogram_stride_px), return_d2=True, grid_patches=gp)
                    h_train = _grid_histogram_and_familiarity(D, grid, self.train_window_px, familiarity=False)[0]
                else:
                    h_train = D.histogram_patches(patches)
            if gate.ok:
                self._buf.add(patches, h_train, gate.target, int(getattr(D, "version_", -1)))
                trained = True
                train_reason = ""
                self._since_refit += 1
            if h_train is not None:
                self._maybe_refit(trained, h_train, gate.target)
        else:
            train_reason = "learning off"
        hf = None
        if hasattr(D, "textons_"):
            if dense:
                if grid is None:
                    grid = D.label_grid(channels, int(self.histogram_stride_px), return_d2=True, grid_patches=gp)
                hf = _grid_histogram_and_familiarity(D, grid, D.window_px)
            else:
                hf = _histogram_and_familiarity(D, window)
        return self._estimate(hf, trained, train_reason)

    def estimate(self, image: np.ndarray, window_px="default") -> AppearanceEstimate:
        """Estimate only (nothing is learned) on the dictionary's window or on ``window_px``
        ((w, h) full-resolution px, None = whole image)."""
        D = self.dictionary
        ch = D.channels(image) if hasattr(D, "textons_") else None
        return self._estimate(self._window(ch, window_px), False, "estimate only")

    def _window(self, channels, window_px="default"):
        D = self.dictionary
        if not hasattr(D, "textons_"):
            return None
        wp = D.window_px if window_px == "default" else window_px
        if self.histogram_stride_px is not None:
            grid = D.label_grid(channels, int(self.histogram_stride_px), return_d2=True)
            return _grid_histogram_and_familiarity(D, grid, wp)
        return _histogram_and_familiarity(D, D.sample_channels(channels, window_px=wp))

    def _maybe_refit(self, trained: bool, h, y):
        D = self.dictionary
        if len(self._buf) < self.min_train:
            return
        if D.version_ != self._fit_version:
            if getattr(D, "frozen_", False) or (
                    self.concurrent and (not self.fitted or self._since_refit >= self.refit_every)):
                self.refit()
            return
        if not trained:
            return
        # ordinary online step with the frame just stored
        self.regressor.partial_fit(h[None], [y])
        if self._since_refit >= self.refit_every:
            self._refit_classes()
        elif np.isfinite(self.threshold_):
            src = y if self.nb_labels == "flow" else float(self.regressor.predict(h[None])[0])
            self.classifier.partial_fit(self.nb_features(h[None]), [int(src > self.threshold_)])

    def refit(self):
        """Recompute the stored histograms with the current dictionary, refit the learner on them,
        then the thresholds and the Naive Bayes."""
        D = self.dictionary
        buf = self._buf
        if len(buf) == 0 or not hasattr(D, "textons_"):
            return self
        # only histograms made with another dictionary version are recomputed (from the raw
        # patches kept); the others, grid histograms included, are already right
        stale = [i for i, v in enumerate(buf.version) if v != D.version_]
        if stale:
            labels = D.label_patches(buf.all_patches(D.patch_px, stale)).reshape(len(stale), -1)   # one product
            K = int(D.n_textons)
            rows = K * np.arange(len(stale))[:, None]
            counts = np.bincount((labels + rows).ravel(), minlength=len(stale) * K).reshape(len(stale), K)
            for i, h in zip(stale, counts / float(labels.shape[1])):
                buf.hist[i] = h
                buf.version[i] = int(D.version_)
        self.regressor.fit(np.stack(buf.hist), np.asarray(buf.y))
        self._fit_version = D.version_
        self._refit_classes()
        return self

    def _refit_classes(self):
        """Re-estimate ε̂_th from the buffer; refit the Naive Bayes on it."""
        H = np.stack(self._buf.hist)
        y = np.asarray(self._buf.y)
        pred = self.regressor.predict(H)
        if self.threshold == "otsu":
            try:
                self.threshold_ = otsu_threshold(pred)
            except ValueError:
                self.threshold_ = float("nan")
        if np.isfinite(self.threshold_):
            src = y if self.nb_labels == "flow" else pred
            cls = (src > self.threshold_).astype(int)
            self._set_nb_projection(H, cls)
            F = self.nb_features(H)
            self.classifier.fit(F, cls)
            if self._nb_ready():
                # how typical the training histograms are of the model: the reference for a new
                # frame's familiarity (frame_familiarity)
                self.evidence_ref_ = np.sort(self.classifier.log_evidence(F))
        self._since_refit = 0

    def _set_nb_projection(self, H: np.ndarray, cls: np.ndarray):
        """What the Naive Bayes will see of a histogram: ``nb_groups_`` (textons grouped by their
        learnt roughness weight) and ``nb_projection_`` (K, m), the map from a histogram to its
        features (group masses, rotated to the within-class eigenbasis with ``nb_decorrelate``)."""
        K = H.shape[1]
        G = int(self.nb_groups or 0)
        if G and hasattr(self.regressor, "texton_weights"):
            w = self.regressor.texton_weights()
            edges = np.quantile(w, np.linspace(0.0, 1.0, G + 1)[1:-1])
            self.nb_groups_ = np.digitize(w, edges)          # (K,) group of each texton, 0 = smoothest
            P = np.eye(G)[self.nb_groups_]                   # (K, G) one-hot
        else:
            self.nb_groups_ = None
            P = np.eye(K)
        if self.nb_decorrelate and np.all(np.bincount(cls, minlength=2) >= 2):
            X = H @ P
            Xc = np.concatenate([X[cls == c] - X[cls == c].mean(axis=0) for c in (0, 1)])
            ev, V = np.linalg.eigh(Xc.T @ Xc / len(Xc))
            # drop the (near-)null directions: the sum-to-one constraint, empty groups
            P = P @ V[:, ev > 1e-9 * max(float(ev.max()), 1e-300)]
        self.nb_projection_ = None if (P.shape[0] == P.shape[1] and np.array_equal(P, np.eye(K))) else P

    def nb_features(self, H: np.ndarray) -> np.ndarray:
        """What the Naive Bayes sees of texton distributions ``H`` (n, K): ``H @ nb_projection_``
        (n, m) — the masses of the ``nb_groups`` groups, decorrelated with ``nb_decorrelate`` —
        or ``H`` itself when neither applies."""
        P = getattr(self, "nb_projection_", None)
        return H if P is None else H @ P

    def frame_familiarity(self, h: np.ndarray, log_evidence: float | None = None) -> float:
        """1 if the histogram ``h`` is as typical of the Naive Bayes' training data as all but the
        least typical ``evidence_alpha`` of its training frames, falling linearly to 0 for a
        histogram less typical than every one of them: ``min(1, F(log p(h)) / alpha)`` with F the
        training frames' distribution of log-evidence.  A new ground or light gives texton
        combinations that no training frame had, even when each patch matches some texton.
        ``log_evidence``: log p(h) if already computed."""
        ref = getattr(self, "evidence_ref_", None)
        if ref is None or ref.size == 0 or not self.evidence_alpha:
            return 1.0
        ev = float(self.classifier.log_evidence(self.nb_features(h[None]))[0]) if log_evidence is None else float(log_evidence)
        rank = np.searchsorted(ref, ev) / ref.size
        return float(min(1.0, rank / float(self.evidence_alpha)))

    def _estimate(self, hf, trained: bool, train_reason: str) -> AppearanceEstimate:
        D = self.dictionary
        version = int(getattr(D, "version_", 0))
        phase = "regression" if self.fitted else "dictionary"
        nan = float("nan")
        if hf is None:
            return AppearanceEstimate(nan, nan, nan, nan, np.zeros(0), nan, trained, train_reason, phase,
                                      False, version, self.n_train, False, "dictionary not initialised")
        h, familiar = hf
        if not self.fitted:
            return AppearanceEstimate(nan, nan, nan, nan, h, familiar, trained, train_reason, phase, False,
                                      version, self.n_train, False, "learner not fitted yet")
        eps = float(self.regressor.predict(h[None])[0])
        p1 = H = H_nb = nan
        if self._nb_ready():
            proba, ev = self.classifier.proba_and_log_evidence(self.nb_features(h[None]))
            q1 = float(proba[0, 1])
            H_nb = binary_entropy_bits(q1)
            # discounted_posterior for two classes and an even prior, in scalar math; familiar:
            # the patches' (each matches a texton) times the frame's (a combination seen before)
            f = familiar * self.frame_familiarity(h, float(ev[0]))
            p1 = f * q1 + (1.0 - f) * 0.5 if self.discount_unfamiliar else q1
            H = binary_entropy_bits(p1)
        return AppearanceEstimate(eps, p1, H, H_nb, h, familiar, trained, train_reason, phase,
                                  version != self._fit_version, version, self.n_train, True)

    # ------------------------------------------------------------------ maps
    def roughness_map(self, image: np.ndarray) -> RoughnessMap:
        """Dense ε̂ map of the whole image (see :mod:`mav_ssl.appearance.dense_map`).

        A linear learner gets the fast map (per-texton weights, box filter); any other learner
        (k-nearest neighbours) is not linear in the histogram, so it gets the paper's sliding-window
        procedure, which is ~70x slower but exact for it.
        """
        if not self.fitted:
            raise ValueError("no roughness map before the learner is fitted")
        if hasattr(self.regressor, "texton_weights"):
            return roughness_map(self.dictionary, self.regressor, image, self.map_window_px, self.map_stride_px)
        return sliding_window_map(self.dictionary, self.regressor, image, self.map_window_px, rng=0)

    def obstacle_mask(self, image: np.ndarray) -> np.ndarray:
        """(H, W) bool: pixels whose 50 × 50 window has ε̂ above ε̂_th (the dense map thresholded
        like a frame: "obstacle" means the same for a window as for the whole view)."""
        if not np.isfinite(self.threshold_):
            raise ValueError("no threshold yet (the learner is not fitted)")
        return self.roughness_map(image).to_image() > self.threshold_

    # ------------------------------------------------------------------ persistence
    def save(self, directory) -> Path:
        """Save dictionary, learner, classifier and settings into ``directory`` (created).
        The training buffer is not saved."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        self.dictionary.save(d / "dictionary.npz")
        if self.fitted:
            self.regressor.save(d / "regressor.npz")
            if self._nb_ready():
                self.classifier.save(d / "classifier.npz")
        params = dict(target=self.target, min_flow_px=self.min_flow_px, min_inliers=self.min_inliers,
                      threshold=self.threshold, nb_labels=self.nb_labels,
                      discount_unfamiliar=self.discount_unfamiliar, evidence_alpha=self.evidence_alpha,
                      nb_groups=self.nb_groups, nb_decorrelate=self.nb_decorrelate,
                      refit_every=self.refit_every,
                      min_train=self.min_train, concurrent=self.concurrent,
                      train_window_px=self.train_window_px, histogram_stride_px=self.histogram_stride_px,
                      map_window_px=self.map_window_px, map_stride_px=self.map_stride_px,
                      buffer_frames=self._buf.capacity,
                      regressor_kind=type(self.regressor).__name__)
        arrays = {}
        if getattr(self, "evidence_ref_", None) is not None:
            arrays["evidence_ref"] = self.evidence_ref_
        if getattr(self, "nb_groups_", None) is not None:
            arrays["nb_groups"] = self.nb_groups_
        if getattr(self, "nb_projection_", None) is not None:
            arrays["nb_projection"] = self.nb_projection_
        save_npz(d / "ssl.npz", "AppearanceSSL", params, arrays,
                 {"threshold": self.threshold_, "fit_version": self._fit_version})
        return d

    @classmethod
    def load(cls, directory) -> "AppearanceSSL":
        """Load what :meth:`save` wrote.  The loaded model estimates at once and keeps learning
        online from the next trustworthy frames (its buffer starts empty)."""
        d = Path(directory)
        params, arrays, sc = load_npz(d / "ssl.npz", "AppearanceSSL")
        kind = params.pop("regressor_kind")
        D = TextonDictionary.load(d / "dictionary.npz")
        reg_cls = {"LinearRoughnessRegressor": LinearRoughnessRegressor,
                   "KNNRoughnessRegressor": KNNRoughnessRegressor}[kind]
        reg = reg_cls.load(d / "regressor.npz") if (d / "regressor.npz").exists() else None
        nb = TextonNaiveBayes.load(d / "classifier.npz") if (d / "classifier.npz").exists() else None
        self = cls(D, reg, nb, **params)
        self.threshold_ = float(sc["threshold"])
        if "evidence_ref" in arrays:
            self.evidence_ref_ = np.asarray(arrays["evidence_ref"], np.float64)
        if "nb_groups" in arrays:
            self.nb_groups_ = np.asarray(arrays["nb_groups"], np.intp)
        if "nb_projection" in arrays:
            self.nb_projection_ = np.asarray(arrays["nb_projection"], np.float64)
        elif "nb_groups" in arrays:          # saved before the decorrelation: plain group masses
            self.nb_projection_ = np.eye(int(self.nb_groups))[self.nb_groups_]
        self._fit_version = int(sc["fit_version"]) if reg is not None else -1
        return self
