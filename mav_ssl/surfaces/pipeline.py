"""The traversable-surface classifier: superpixels → features → world model → MRF → ground map.

One frame (``SurfaceClassifier.classify``):

1. EGBIS superpixels and their region graph (:mod:`.superpixels`);
2. colour + Gabor features, per-superpixel means (:mod:`.features`);
3. nearest world-model Gaussian: λ_i, π_i (:mod:`.world_model`);
4. MRF field ``h_i = π_i λ_i - b + κ_g ζ'_i - κ_o o_i`` (b the obstacle bias: the decision
   threshold on the appearance evidence; the motion cue of :mod:`.motion`, when given:
   ζ' agreement with the ground's predicted motion, o textured disagreement; κ_g < κ_o because
   agreement is weak evidence — an object close to the ground, or far ahead, moves almost as the
   ground does — while a textured patch that disagrees cannot be ground once the FOE check has
   vouched for the predicted motion)
   and edge weights ``w_ij = β exp(-c u_ij)``, u_ij the mean Sobel magnitude (grey levels/px) on
   the shared boundary (paper eqs. 4–8); minimised exactly by graph cut (default) or by the
   paper's annealed Gibbs sampler (:mod:`.mrf`);
5. the per-pixel ground map and a ground probability: for region i, the MRF's conditional
   ``P(y_i = +1 | neighbours at the minimum) = 1 / (1 + exp(-2 f_i / T_p))`` with ``f_i`` the local
   field at the minimiser; the MRF's own belief, cheap, and 0.5 where the evidence balances.

``self_supervise`` is the update phase the paper left as future work: superpixels whose motion
evidence is confident (``|z_i| >= z_min``), and whose label the motion-aware MRF agrees with, are
added to the world model with that label (incremental D-Fusion).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from .features import COLOUR_SIGMA_PX, GaborBank, pixel_features, region_gaussians, region_means
from .gaussians import GaussianSet
from .mrf import MRFProblem, energy, gibbs_anneal, local_field, solve_graphcut
from .motion import MotionCue
from .superpixels import RegionGraph, Superpixels, region_graph, segment
from .world_model import GROUND, OBSTACLE, Classification, WorldModel

__all__ = ["SurfaceParams", "RegionFrame", "SurfaceMap", "SurfaceClassifier", "describe", "sobel_magnitude", "mrf_problem",
           "labelled_gaussians", "fit_world_model"]


@dataclass(frozen=True)
class SurfaceParams:
    """Parameters of the classifier (units in brackets).

    seg_scale, seg_sigma, seg_min_size_px, seg_downsample : EGBIS (see ``superpixels.segment``).
    colour_sigma_px : σ of the local colour features (pixels; ``features.pixel_features``); 0 (default)
        is the paper's per-pixel colour. Measured, not a gain on every seed (docs/surfaces.md,
        "Local colour").
    texture_contrast : the Gabor features measure texture contrast (energy relative to the local
        luminance, ``features.pixel_features``) rather than raw energy, so that a surface in shadow
        has the texture it has in sun. Off by default: measured, it did not help the motion-aware
        classifier (docs/surfaces.md, "Texture contrast").
    beta : weight of the smoothness term (energy units per edge).
    obstacle_bias : b, subtracted from every region's field (energy units, before the area
        scaling, so per mean-sized region): the threshold at which the appearance evidence
        π_i λ_i calls a region ground. The nearest-Gaussian margin has no term for how often
        each label is wrong; b > 0 asks for more evidence before calling a region ground.
        Chosen by cross-validation with β and c.
    edge_c : c of ω = exp(-c u) [1 / (grey levels / px)].
    kappa_ground : weight of the motion agreement ζ' in the field (energy units).
    kappa_obstacle : weight of the motion disagreement o in the field (energy units).
    kappa_motion : weight of the learnt motion log-likelihood ratio L_i (``motion_model``): the
        field gets ``kappa_motion * L_i / 2`` (used only with a fitted MotionLikelihood; the
        κ_g, κ_o terms are the alternative for a classifier without labelled motion data).
    confidence_cap : π_i is clipped to this (energy units): one very distant Gaussian must not
        make a superpixel immune to its neighbours.
    prob_temperature : T_p of the ground probability.
    min_inconsistency : o_i below this gives no obstacle evidence, above it counts as
        ``(o - o_min) / (1 - o_min)``: ground next to an obstacle is partly occluded or uncovered
        by the obstacle's parallax, so a small inconsistent fraction is expected on ground too.
    weighting : "paper" (eqs. 4, 6 as written: one vote per superpixel and per edge) or "area"
        (the field scaled by the region's size over the mean size, each edge weight by its
        boundary length over the mean: the energy then approximates a pixel-level MRF, so a few
        small regions cannot outvote a large one).
    gibbs_t_start, gibbs_t_end, gibbs_sweeps : annealing schedule of the Gibbs sampler
        (``solver="gibbs"``): temperatures in energy units, geometric, over that many sweeps.
    """

    seg_scale: float = 70.0
    seg_sigma: float = 0.5
    seg_min_size_px: int = 40
    seg_downsample: int = 3
    colour_sigma_px: float = COLOUR_SIGMA_PX
    texture_contrast: bool = False
    beta: float = 0.5
    obstacle_bias: float = 0.0
    edge_c: float = 0.1
    kappa_ground: float = 0.0
    kappa_obstacle: float = 4.0
    kappa_motion: float = 0.0
    confidence_cap: float = 20.0
    prob_temperature: float = 1.0
    weighting: str = "area"
    min_inconsistency: float = 0.0
    gibbs_t_start: float = 2.0
    gibbs_t_end: float = 0.02
    gibbs_sweeps: int = 60


@dataclass(frozen=True, eq=False)
class RegionFrame:
    """Everything about one image that does not depend on the world model.

    Attributes
    ----------
    superpixels : the segmentation.
    graph : its region adjacency graph.
    features : (H, W, d) float32 pixel features.
    counts : (n,) int64 region sizes; means : (n, d) float64 region feature means.
    edge_strength : (m,) float64 u_ij, mean Sobel magnitude on each shared boundary (grey levels/px).
    """

    superpixels: Superpixels
    graph: RegionGraph
    features: np.ndarray
    counts: np.ndarray
    means: np.ndarray
    edge_strength: np.ndarray


@dataclass(frozen=True, eq=False)
class SurfaceMap:
    """Ground/obstacle classification of one frame.

    Attributes
    ----------
    ground_mask : (H, W) bool, pixels classified as ground.
    p_ground : (H, W) float32 in [0, 1], ground probability (see the module notes).
    region_label : (n,) int8, y_i ∈ {-1, +1} (MRF result; λ_i when ``mrf=False``).
    initial_label : (n,) int8, λ_i; confidence : (n,) float64, π_i.
    motion_evidence : (n,) float64 z_i, or None if no motion cue was used.
    energy : MRF energy of region_label (NaN when ``mrf=False``).
    timings_s : seconds per stage.
    frame : the RegionFrame it was computed from.
    valid : bool; reason : str.
    """

    ground_mask: np.ndarray
    p_ground: np.ndarray
    region_label: np.ndarray
    initial_label: np.ndarray
    confidence: np.ndarray
    motion_evidence: np.ndarray | None
    energy: float
    timings_s: dict = field(default_factory=dict)
    frame: RegionFrame | None = None
    valid: bool = True
    reason: str = ""


def mrf_problem(frame: RegionFrame, cls: Classification, params: SurfaceParams, motion: MotionCue | None = None,
                motion_model=None) -> MRFProblem:
    """The MRF of one frame: field ``h_i = π_i λ_i - b (+ motion terms)``, weights ``β exp(-c u_ij)``.

    Parameters
    ----------
    frame : the frame's regions and graph.
    cls : the world model's classification of ``frame.means`` (λ_i, π_i).
    params : β, c, b, κ, the confidence cap and the weighting.
    motion : the frame's motion cue, or None (an invalid cue is ignored).
    motion_model : optional fitted ``motion_model.MotionLikelihood``; with ``params.kappa_motion``
        > 0 its log ratio L_i enters as ``kappa_motion * L_i / 2``.
    """
    p = params
    pi = np.minimum(cls.confidence, p.confidence_cap)
    h = pi * cls.label - p.obstacle_bias
    if motion is not None and motion.valid:
        o = np.maximum(motion.inconsistent - p.min_inconsistency, 0.0) / (1.0 - p.min_inconsistency)
        h = h + p.kappa_ground * motion.agreement - p.kappa_obstacle * o
        if p.kappa_motion and motion_model is not None:
            h = h + 0.5 * p.kappa_motion * motion_model.log_ratio(motion.agreement, motion.inconsistent)
    w = p.beta * np.exp(-p.edge_c * frame.edge_strength)
    if p.weighting == "area":
        h = h * (frame.counts / max(frame.counts.mean(), 1.0))
        bc = frame.graph.boundary_count
        w = w * (bc / max(bc.mean(), 1.0)) if bc.size else w
    elif p.weighting != "paper":
        raise ValueError(f"weighting must be 'paper' or 'area', got {p.weighting!r}")
    return MRFProblem(h, frame.graph.edges, w)


def sobel_magnitude(gray: np.ndarray) -> np.ndarray:
    """(H, W) float32 gradient magnitude (grey levels per pixel): 3×3 Sobel ÷ 8."""
    g = np.asarray(gray, dtype=np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    return cv2.magnitude(gx, gy) * 0.125


def describe(image_bgr: np.ndarray, params: SurfaceParams | None = None, bank: GaborBank | None = None,
             north_deg: float | None = None) -> RegionFrame:
    """Superpixels, region graph, features, region means and edge strengths of one BGR image.

    ``north_deg``: for a downward camera, the direction of world north in the image
    (``features.north_in_image_deg`` of the camera attitude); the Gabor bank is then steered by it
    so that its orientations are fixed on the ground (None: the bank as given, image-fixed).
    """
    p = params or SurfaceParams()
    bank = bank or GaborBank()
    if north_deg is not None:
        bank = bank.steered(north_deg)
    img = np.asarray(image_bgr)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image_bgr must be HxWx3 uint8, got {img.shape} {img.dtype}")
    sp = segment(img, scale=p.seg_scale, sigma=p.seg_sigma, min_size_px=p.seg_min_size_px, downsample=p.seg_downsample)
    graph = region_graph(sp.labels)
    feats = pixel_features(img, bank, contrast=p.texture_contrast, colour_sigma_px=p.colour_sigma_px)
    counts, means = region_means(feats, sp.labels, sp.n)
    u = graph.boundary_mean(sobel_magnitude(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)))
    return RegionFrame(sp, graph, feats, counts, means, u)


def labelled_gaussians(frame: RegionFrame, ground_mask: np.ndarray, min_purity: float = 0.9):
    """Region Gaussians of a labelled image and their labels, for D-Fusion.

    A region takes the majority label of its pixels (from ``ground_mask``, (H, W) bool); regions
    less pure than ``min_purity`` straddle a ground/obstacle boundary and are left out.
    Returns ``(GaussianSet, labels (k,) int8)``.
    """
    sp = frame.superpixels
    gm = np.asarray(ground_mask, dtype=bool)
    if gm.shape != sp.labels.shape:
        raise ValueError(f"ground_mask {gm.shape} differs from the image {sp.labels.shape}")
    frac = np.bincount(sp.labels.ravel(), weights=gm.ravel(), minlength=sp.n) / np.maximum(sp.sizes, 1)
    lab = np.where(frac >= 0.5, GROUND, OBSTACLE).astype(np.int8)
    pure = np.maximum(frac, 1 - frac) >= min_purity
    # statistics of the majority-label pixels only
    pix_ok = gm == (lab[sp.labels] == GROUND)
    cnt, mu, C = region_gaussians(frame.features, sp.labels, sp.n, mask=pix_ok)
    idx = np.flatnonzero(pure & (cnt > 1))
    return GaussianSet(cnt[idx], mu[idx], C[idx]), lab[idx]


class SurfaceClassifier:
    """Per-superpixel ground/obstacle classifier with an MRF and a ground-plane motion cue.

    Parameters
    ----------
    world_model : a fitted (or empty, for self-supervision from nothing) :class:`WorldModel`.
    params : :class:`SurfaceParams`.
    bank : Gabor bank (default: the paper's 5 frequencies × 4 orientations).
    motion_model : optional fitted ``motion_model.MotionLikelihood`` (used with
        ``params.kappa_motion`` > 0).
    """

    def __init__(self, world_model: WorldModel, params: SurfaceParams | None = None, bank: GaborBank | None = None,
                 motion_model=None):
        self.world_model = world_model
        self.params = params or SurfaceParams()
        self.bank = bank or GaborBank()
        self.motion_model = motion_model

    def describe(self, image_bgr: np.ndarray, north_deg: float | None = None) -> RegionFrame:
        """:func:`describe` with this classifier's parameters and bank (steered by ``north_deg`` if given)."""
        return describe(image_bgr, self.params, self.bank, north_deg)

    def problem(self, frame: RegionFrame, motion: MotionCue | None = None, cls: Classification | None = None):
        """(MRFProblem, λ, π) for a frame and an optional motion cue (``cls``: the world model's
        classification of the frame's regions, if already computed)."""
        cls = self.world_model.classify(frame.means) if cls is None else cls
        return mrf_problem(frame, cls, self.params, motion, self.motion_model), cls.label, np.minimum(cls.confidence, self.params.confidence_cap)

    def classify(
        self,
        image_bgr: np.ndarray | None = None,
        motion: MotionCue | None = None,
        *,
        frame: RegionFrame | None = None,
        mrf: bool = True,
        solver: str = "graphcut",
        rng=None,
        north_deg: float | None = None,
    ) -> SurfaceMap:
        """Classify one frame (give the image, or a ``frame`` from :meth:`describe`).

        Parameters
        ----------
        motion : the frame's motion cue (None: appearance only; an invalid cue is ignored).
        mrf : False gives the world model's nearest-Gaussian labels λ_i alone.
        solver : "graphcut" (exact) or "gibbs" (annealed sampler, seeded by ``rng``).
        north_deg : downward camera: direction of north in the image, to steer the Gabor bank
            (see :func:`describe`); ignored when ``frame`` is given.
        """
        if solver not in ("graphcut", "gibbs"):
            raise ValueError(f"solver must be 'graphcut' or 'gibbs', got {solver!r}")
        t = {}
        t0 = time.perf_counter()
        if frame is None:
            if image_bgr is None:
                raise ValueError("classify needs image_bgr or frame")
            frame = self.describe(image_bgr, north_deg)
            t["describe"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        prob, lam, pi = self.problem(frame, motion)
        t["world_model"] = time.perf_counter() - t1
        t2 = time.perf_counter()
        reason = ""
        if self.world_model.n_gaussians == 0 and (motion is None or not motion.valid):
            reason = "empty world model and no motion cue: nothing to classify with"
        if mrf:
            if solver == "graphcut":
                y = solve_graphcut(prob)
            else:
                y0 = np.where(lam != 0, lam, OBSTACLE)
                p = self.params
                y, _ = gibbs_anneal(prob, y0, rng=rng, n_sweeps=p.gibbs_sweeps, t_start=p.gibbs_t_start, t_end=p.gibbs_t_end)
            e = energy(prob, y)
            f = local_field(prob, y)
        else:
            y = np.where(lam != 0, lam, OBSTACLE).astype(np.int8)
            e = float("nan")
            f = prob.field
        t["mrf"] = time.perf_counter() - t2
        pr = 0.5 * (1.0 + np.tanh(f / self.params.prob_temperature))  # 1/(1+exp(-2f/T))
        labels = frame.superpixels.labels
        return SurfaceMap(
            ground_mask=(y == GROUND)[labels],
            p_ground=pr.astype(np.float32)[labels],
            region_label=np.asarray(y, np.int8),
            initial_label=np.asarray(lam, np.int8),
            confidence=pi,
            motion_evidence=None if motion is None or not motion.valid else motion.evidence,
            energy=e,
            timings_s=t,
            frame=frame,
            valid=not reason,
            reason=reason,
        )

    def self_supervise(self, result: SurfaceMap, motion: MotionCue, z_min: float = 0.5, agree: bool = True) -> int:
        """Teach the world model from one frame's confident motion evidence; returns regions added.

        Regions with ``|z_i| >= z_min`` take the label sign(z_i); with ``agree`` only those where the
        motion-aware MRF result has the same label. Their Gaussians are fused in by
        ``WorldModel.partial_fit`` (incremental D-Fusion).
        """
        if not motion.valid or result.frame is None:
            return 0
        z = motion.evidence
        sel = np.abs(z) >= z_min
        lab = np.where(z > 0, GROUND, OBSTACLE).astype(np.int8)
        if agree:
            sel &= result.region_label == lab
        idx = np.flatnonzero(sel)
        if idx.size == 0:
            return 0
        fr = result.frame
        cnt, mu, C = region_gaussians(fr.features, fr.superpixels.labels, fr.superpixels.n)
        self.world_model.partial_fit(GaussianSet(cnt[idx], mu[idx], C[idx]), lab[idx])
        return int(idx.size)


def fit_world_model(frames, ground_masks, radii=(1.0, 2.0), params: SurfaceParams | None = None,
                    model_kw: dict | None = None, n_folds: int = 2):
    """D-Fusion world model from labelled images, with the merge radius R chosen by cross-validation.

    R trades specificity for generalisation (small R: many tight Gaussians; large R: few broad
    ones) and the best value depends on the environment, so it is picked on the calibration set
    itself: images are split into ``n_folds`` interleaved folds, a model is fitted on the others and
    the MRF classification of the held-out fold scored by pooled Youden J = TPR - FPR (ground
    pixels); the best R (ties → larger, fewer Gaussians) is refitted on every image.

    Parameters
    ----------
    frames : sequence of :class:`RegionFrame` (from :func:`describe`).
    ground_masks : matching (H, W) bool ground truth.
    radii : candidate R values.

    Returns
    -------
    (WorldModel, {R: J})
    """
    frames, masks = list(frames), list(ground_masks)
    if len(frames) != len(masks) or not frames:
        raise ValueError(f"need as many masks as frames (and at least one), got {len(frames)} and {len(masks)}")
    model_kw = dict(model_kw or {})
    model_kw.pop("merge_radius", None)
    labelled = [labelled_gaussians(f, m) for f, m in zip(frames, masks)]

    def fit(idx, R):
        return WorldModel(merge_radius=R, **model_kw).fit(
            GaussianSet.concat([labelled[i][0] for i in idx]), np.concatenate([labelled[i][1] for i in idx]))

    scores = {}
    k = min(n_folds, len(frames))
    if k >= 2 and len(radii) > 1:
        folds = [list(range(j, len(frames), k)) for j in range(k)]
        for R in radii:
            tp = fp = P = N = 0
            for j, held in enumerate(folds):
                rest = [i for f in folds[:j] + folds[j + 1:] for i in f]
                clf = SurfaceClassifier(fit(rest, R), params)
                for i in held:
                    pred = clf.classify(frame=frames[i]).ground_mask
                    truth = np.asarray(masks[i], bool)
                    tp += np.count_nonzero(pred & truth)
                    fp += np.count_nonzero(pred & ~truth)
                    P += np.count_nonzero(truth)
                    N += truth.size - np.count_nonzero(truth)
            scores[float(R)] = tp / max(P, 1) - fp / max(N, 1)
        best = max(sorted(scores), key=lambda r: (round(scores[r], 6), r))
    else:
        best = float(radii[-1] if len(radii) else WorldModel().merge_radius)
    return fit(range(len(frames)), best), scores
