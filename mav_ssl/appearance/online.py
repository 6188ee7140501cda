"""Self-supervised learning of obstacle appearance in flight: flow teaches, appearance takes over.

:class:`AppearanceSSL` runs once per frame.  What is learned when:

1. **Dictionary phase.**  Every frame's random patches (``n_patches`` from the central window)
   update the texton dictionary until it converges and freezes.  Frames whose flow is trustworthy
   are already stored (their raw patches and their ε*), not yet learned from.
2. **Regression phase.**  When the dictionary freezes — or whenever its ``version_`` differs from
   the one the learners were fitted with (e.g. after ``unfreeze`` in a new environment) — the stored
   histograms are *recomputed from the stored raw patches* with the current dictionary and the
   learner and the Naive Bayes are refitted on them.  That is how a changed dictionary is handled:
   no training pair made with an old dictionary survives.  From then on each trustworthy frame
   is learned online (``partial_fit``), and the buffer keeps the latest ``buffer_frames`` of them.
   With ``concurrent=True`` the regression starts before the dictionary has frozen (paper
   footnote 1): the learners are refitted from the buffer every ``refit_every`` trustworthy frames
   while the dictionary keeps changing, and ``AppearanceEstimate.stale`` says when the dictionary
   moved since.

A frame is *trustworthy* (trains) when its ``FlowFit`` is valid, it moved enough for ε* to mean
something (``mean_flow_px >= min_flow_px``) and has at least ``min_inliers`` inliers; the learner never
sees anything else.  Every frame — hover included — gets an estimate once learning has produced one.

The Naive Bayes classes are "obstacle" = ε > ε_th and "no obstacle"; ε_th is ``threshold`` (a
number, target units) or, with ``"otsu"``, Otsu's split of the logarithm of the stored ε* values
(flat-ground noise floor vs obstacles, decades apart), re-estimated on every refit (no ground truth).  ``nb_labels="flow"`` labels training frames by their ε*;
``"prediction"`` by the learner's ε̂ (the paper's choice: the classifier then models where the
regression is sure).  High entropy H (bits) means "appearance unsure here": the caller should rely
on flow; the learner keeps learning from every trustworthy frame, so it adapts (§IV of the paper).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._io import load_npz, save_npz
from .dense_map import RoughnessMap, roughness_map
from .patches import PatchSet
from .regression import KNNRoughnessRegressor, LinearRoughnessRegressor
from .textons import TextonDictionary, texton_histogram
from .uncertainty import TextonNaiveBayes, otsu_threshold

__all__ = ["AppearanceSSL", "AppearanceEstimate", "TrainingGate", "training_gate"]

TARGETS = ("roughness_px", "roughness_rel")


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
    """What appearance says about one frame.

    Attributes
    ----------
    roughness : ε̂ (the learner's target unit; px/frame for "roughness_px"), NaN until learned.
    p_obstacle : Naive Bayes posterior of ε > ε_th, NaN until both classes were seen.
    entropy_bits : Shannon entropy of that posterior (0 sure .. 1 unsure), NaN likewise.
    histogram : (K,) texton distribution of the frame's window (empty before the dictionary exists).
    trained : this frame taught the learners; train_reason says why not otherwise.
    phase : "dictionary" (textons still learning, learners not yet fitted) or "regression".
    stale : the dictionary changed since the learners were last fitted (concurrent mode only).
    dictionary_version : the dictionary's ``version_`` used for ``histogram``.
    n_train : trustworthy frames stored.
    valid : an ε̂ is available; reason says why not otherwise.
    """

    roughness: float
    p_obstacle: float
    entropy_bits: float
    histogram: np.ndarray
    trained: bool
    train_reason: str
    phase: str
    stale: bool
    dictionary_version: int
    n_train: int
    valid: bool
    reason: str = ""


class _Buffer:
    """FIFO of trustworthy frames: raw patches (to recompute histograms), histogram, ε*."""

    def __init__(self, capacity: int):
        self.capacity = int(capacity)
        self.luma: list[np.ndarray] = []     # (d, n) uint8 — exact: grey levels are integers
        self.extra: list[np.ndarray] = []    # (2 or 4, n) float32: mean, contrast (, chroma) rows
        self.hist: list[np.ndarray] = []
        self.y: list[float] = []

    def __len__(self):
        return len(self.y)

    def add(self, patches: PatchSet, hist: np.ndarray | None, y: float):
        d = patches.patch_px ** 2
        self.luma.append(patches.data[:d].astype(np.uint8))
        self.extra.append(patches.data[d:].copy())
        self.hist.append(hist)
        self.y.append(float(y))
        if len(self.y) > self.capacity:
            for lst in (self.luma, self.extra, self.hist, self.y):
                del lst[0]

    def patches(self, i: int, patch_px: int) -> PatchSet:
        return PatchSet(np.concatenate([self.luma[i].astype(np.float32), self.extra[i]], axis=0), patch_px)


class AppearanceSSL:
    """Online self-supervised appearance model (see module docstring).

    Parameters
    ----------
    dictionary : TextonDictionary or None (default: ``TextonDictionary(rng=rng)``)
    regressor : learner with partial_fit/fit/predict, or None (default LinearRoughnessRegressor())
    classifier : TextonNaiveBayes or None (default ``TextonNaiveBayes(n_patches=dictionary.n_patches)``)
    target : "roughness_px" (ε*, px/frame, the paper's) or "roughness_rel" (ε*/mean flow)
    min_flow_px : float, default 1.0 — least mean flow (px/frame) of a training frame
    min_inliers : int, default 0
    threshold : "otsu" or float — ε_th of the Naive Bayes classes (target units)
    nb_labels : "flow" or "prediction"
    buffer_frames : int, default 2000
    refit_every : int, default 50 — trustworthy frames between threshold / NB refits from the buffer
    min_train : int, default 20 — stored frames needed before the first fit
    concurrent : bool, default False
    train_window_px : (w, h) or None, default None — window of the training patches; None = the whole
        image, the field of view the flow's ε* is measured over.  Estimates use the dictionary's
        ``window_px`` (the central 160 × 120 by default, where the vehicle would land).
    map_window_px, map_stride_px : dense map window and grid step
    rng : seed or Generator (used for the default dictionary)
    """

    def __init__(self, dictionary=None, regressor=None, classifier=None, target="roughness_px",
                 min_flow_px=1.0, min_inliers=0, threshold="otsu", nb_labels="flow", buffer_frames=2000,
                 refit_every=50, min_train=20, concurrent=False, train_window_px=None, map_window_px=50,
                 map_stride_px=3, rng=None):
        if target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
        if nb_labels not in ("flow", "prediction"):
            raise ValueError(f"nb_labels must be 'flow' or 'prediction', got {nb_labels!r}")
        if not (threshold == "otsu" or isinstance(threshold, (int, float))):
            raise ValueError(f"threshold must be 'otsu' or a number, got {threshold!r}")
        self.dictionary = dictionary if dictionary is not None else TextonDictionary(rng=rng)
        self.regressor = regressor if regressor is not None else LinearRoughnessRegressor()
        self.classifier = (classifier if classifier is not None
                           else TextonNaiveBayes(n_patches=self.dictionary.n_patches))
        self.target = target
        self.min_flow_px = float(min_flow_px)
        self.min_inliers = int(min_inliers)
        self.threshold = threshold
        self.nb_labels = nb_labels
        self.refit_every = int(refit_every)
        self.min_train = int(min_train)
        self.concurrent = bool(concurrent)
        self.train_window_px = train_window_px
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
        """Learn from this frame if its flow is trustworthy (and learning is on), then estimate."""
        D = self.dictionary
        gate = training_gate(flow_fit, self.target, self.min_flow_px, self.min_inliers)
        trained = False
        train_reason = gate.reason
        if self.learning_:
            # training patches from the flow's field of view, so that q and ε* describe the same area
            patches = D.sample(image, window_px=self.train_window_px)
            if not getattr(D, "frozen_", False):
                D.partial_fit_patches(patches)
            if hasattr(D, "textons_"):
                h_train = D.histogram_patches(patches)
            else:
                h_train = None
            if gate.ok:
                self._buf.add(patches, h_train, gate.target)
                trained = True
                train_reason = ""
                self._since_refit += 1
            if h_train is not None:
                self._maybe_refit(trained, h_train, gate.target)
        else:
            train_reason = "learning off"
        h = D.transform(image) if hasattr(D, "textons_") else None
        return self._estimate(h, trained, train_reason)

    def estimate(self, image: np.ndarray) -> AppearanceEstimate:
        """Estimate only: nothing is learned from this frame."""
        D = self.dictionary
        h = D.transform(image) if hasattr(D, "textons_") else None
        return self._estimate(h, False, "estimate only")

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
            self.classifier.partial_fit(h[None], [int(src > self.threshold_)])

    def refit(self):
        """Recompute the stored histograms with the current dictionary, refit the learner on them,
        then the threshold and the Naive Bayes."""
        D = self.dictionary
        buf = self._buf
        if len(buf) == 0 or not hasattr(D, "textons_"):
            return self
        # all stored patches in one matrix product
        allp = PatchSet(np.concatenate([buf.patches(i, D.patch_px).data for i in range(len(buf))], axis=1),
                        D.patch_px)
        labels = D.label_patches(allp).reshape(len(buf), -1)
        K = int(D.n_textons)
        counts = np.bincount((labels + K * np.arange(len(buf))[:, None]).ravel(), minlength=len(buf) * K)
        buf.hist = list(counts.reshape(len(buf), K) / float(labels.shape[1]))
        self.regressor.fit(np.stack(buf.hist), np.asarray(buf.y))
        self._fit_version = D.version_
        self._refit_classes()
        return self

    def _refit_classes(self):
        """Re-estimate ε_th (Otsu) from the stored ε* and refit the Naive Bayes on the buffer."""
        H = np.stack(self._buf.hist)
        y = np.asarray(self._buf.y)
        if self.threshold == "otsu":
            try:
                self.threshold_ = otsu_threshold(y, log=True)
            except ValueError:
                self.threshold_ = float("nan")
        if np.isfinite(self.threshold_):
            src = y if self.nb_labels == "flow" else self.regressor.predict(H)
            self.classifier.fit(H, (src > self.threshold_).astype(int))
        self._since_refit = 0

    def _estimate(self, h, trained: bool, train_reason: str) -> AppearanceEstimate:
        D = self.dictionary
        version = int(getattr(D, "version_", 0))
        phase = "regression" if self.fitted else "dictionary"
        nan = float("nan")
        if h is None:
            return AppearanceEstimate(nan, nan, nan, np.zeros(0), trained, train_reason, phase, False, version,
                                      self.n_train, False, "dictionary not initialised")
        if not self.fitted:
            return AppearanceEstimate(nan, nan, nan, h, trained, train_reason, phase, False, version,
                                      self.n_train, False, "learner not fitted yet")
        eps = float(self.regressor.predict(h[None])[0])
        p1 = H = nan
        if self._nb_ready():
            p = self.classifier.predict_proba(h[None])[0]
            p1 = float(p[1])
            H = float(self.classifier.entropy_bits(h[None])[0])
        return AppearanceEstimate(eps, p1, H, h, trained, train_reason, phase, version != self._fit_version,
                                  version, self.n_train, True)

    # ------------------------------------------------------------------ maps and batch use
    def roughness_map(self, image: np.ndarray) -> RoughnessMap:
        """Fast dense ε̂ map of the whole image (see :mod:`mav_ssl.appearance.dense_map`)."""
        if not self.fitted:
            raise ValueError("no roughness map before the learner is fitted")
        return roughness_map(self.dictionary, self.regressor, image, self.map_window_px, self.map_stride_px)

    def histograms(self, images) -> np.ndarray:
        """Texton distributions of several images (no learning): (n, K)."""
        return np.stack([self.dictionary.transform(im) for im in images])

    # ------------------------------------------------------------------ persistence
    def save(self, directory) -> Path:
        """Save dictionary, learner, classifier and settings into ``directory`` (created)."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        self.dictionary.save(d / "dictionary.npz")
        if self.fitted:
            self.regressor.save(d / "regressor.npz")
            if self._nb_ready():
                self.classifier.save(d / "classifier.npz")
        params = dict(target=self.target, min_flow_px=self.min_flow_px, min_inliers=self.min_inliers,
                      threshold=self.threshold, nb_labels=self.nb_labels, refit_every=self.refit_every,
                      min_train=self.min_train, concurrent=self.concurrent, map_window_px=self.map_window_px,
                      map_stride_px=self.map_stride_px, buffer_frames=self._buf.capacity,
                      regressor_kind=type(self.regressor).__name__)
        save_npz(d / "ssl.npz", "AppearanceSSL", params, {},
                 {"threshold": self.threshold_, "fit_version": self._fit_version})
        return d

    @classmethod
    def load(cls, directory) -> "AppearanceSSL":
        """Load what :meth:`save` wrote.  The training buffer is not saved: the loaded model
        predicts at once and keeps learning online from the next trustworthy frames."""
        d = Path(directory)
        params, _, sc = load_npz(d / "ssl.npz", "AppearanceSSL")
        kind = params.pop("regressor_kind")
        buffer_frames = params.pop("buffer_frames")
        D = TextonDictionary.load(d / "dictionary.npz")
        reg_cls = {"LinearRoughnessRegressor": LinearRoughnessRegressor,
                   "KNNRoughnessRegressor": KNNRoughnessRegressor}[kind]
        reg = reg_cls.load(d / "regressor.npz") if (d / "regressor.npz").exists() else None
        nb = TextonNaiveBayes.load(d / "classifier.npz") if (d / "classifier.npz").exists() else None
        self = cls(D, reg, nb, buffer_frames=buffer_frames, **params)
        self.threshold_ = float(sc["threshold"])
        self._fit_version = int(sc["fit_version"]) if reg is not None else -1
        return self
