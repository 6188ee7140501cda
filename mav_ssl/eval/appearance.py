"""``mav-ssl eval appearance``: self-supervised appearance learning on rendered flights, scored by truth.

The vehicle learns in environment E1 (scenario ``obstacle_field``) while flying survey passes at
``HEIGHT_M`` and ``SPEED_M_S`` over every obstacle and over some clear ground: its flow pipeline
(FAST+LK tracking → gyro derotation → RANSAC planar fit) gives ε* on every frame pair, and
:class:`~mav_ssl.appearance.online.AppearanceSSL` learns the texton dictionary, then f(q) ≈ ε*, the
thresholds and the Naive Bayes from the frames whose flow is trustworthy.  The learner never sees
ground truth; only this scorer reads it.  Then, with learning off, it is tested on:

* **held-out E1 flights** — new passes (other headings, offsets, seeds) over every obstacle and
  over clear ground.  ``nrmse_test`` = RMSE(ε̂ − ε*) / range(ε*) over the frames whose flow passes
  the training gate, ε̂ from the whole image (the field of view ε* is measured over) — the paper's
  measure.  ``nb_error_e1``: error of the Naive Bayes class against the class of ε̂ (ε̂ > ε̂_th),
  the paper's definition (it labels by ε̂); ``nb_error_e1_flow`` against the class of ε* instead.
  ``entropy_mean_e1``: mean entropy (bits) of the (discounted) posterior.  For scale,
  ``nrmse_test_cover_oracle`` / ``nrmse_test_geometry_oracle`` are the same measure for a least-
  squares fit of ε* *on this test set itself* from the true obstacle cover (and the true
  parallax-weighted cover): how much of ε* any frame-level predictor can explain;
  ``nrmse_test_texture_cover_oracle`` fits it on the true cover of each obstacle texture (perfect
  texture recognition, no height within a texture).
* **the paper's protocol** — a random ``HOLDOUT_FRACTION`` of the learning frames withheld from the
  learners (the paper splits its frames 80/20 at random): ``nrmse_test_random_frames``,
  ``nb_error_e1_random_frames``.  Neighbouring frames are near-duplicates, so this is optimistic;
  it is reported to compare with the paper, the held-out passes are the real test.
* **hover frames** (``HOVER_S`` s at each of the 39 obstacles and 14 clear spots, no lateral motion, so
  flow says nothing): ``hover_auc`` = ROC AUC of ε̂ of the central 160 × 120 window for "obstacles
  cover more than ``COVER_MIN`` of that window" (renderer truth); ``hover_auc_flow`` is the same
  score for ε* on the hover frames whose flow fit is valid at all (usually few).
* **dense map** on every ``MAP_EVERY``-th held-out and hover frame: ``map_iou`` = pooled IoU
  (Σ intersections / Σ unions) of ``AppearanceSSL.obstacle_mask`` (map above ε̂_th, which was set
  from training data only) with the renderer's obstacle mask.
* **E2** (``obstacle_field_e2``: gravel ground, other obstacle textures, other light), model from
  E1: ``nb_error_e2`` (against the class of the E1 model's ε̂, as the paper), ``entropy_mean_e2``,
  and for diagnosis ``nrmse_e2``, the plain Naive Bayes entropies and the familiar-patch fractions.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..camera import CameraModel, camera_pose
from ..progress import info, progress
from .metrics import roc_auc

COVER_MIN = 0.05          # hover truth: obstacle pixels in the central window above this fraction
CENTRAL_WH = (160, 120)   # the paper's landing window of a 320 x 240 frame
HEIGHT_M = 6.0            # survey height above the ground (obstacles are 0.3-4 m tall)
SPEED_M_S = 1.5
FPS = 30.0
PASS_S = 2.0              # one survey pass
HOVER_S = 0.5
MAP_EVERY = 3
TEST_PASS_S = 1.5
HOLDOUT_FRACTION = 0.2    # the paper's protocol: a random 20 % of the learning frames never trained on
CLEAR_SPOTS_E1 = ((-32, 0), (-16, 0), (0, 0), (16, 16), (32, -16), (0, 8), (-20, -24), (10, 24),
                  (-5, -8), (25, 8), (30, -24), (-28, 8), (5, -24), (12, -8))   # empty cells / clear lines
CLEAR_SPOTS_E2 = ((-16, -16), (32, 16), (0, 0))                               # incl. the flat grass patches


@dataclass(frozen=True, eq=False)
class SimFrame:
    """One rendered frame, what the flow said about it, and (for scoring only) the truth."""

    image: np.ndarray            # (H, W, 3) uint8 BGR
    fit: object                  # FlowFit of the pair (previous, this) or None
    obstacle_mask: np.ndarray    # (H, W) bool, renderer truth
    cover: float                 # obstacle fraction of the central window (truth)
    full_cover: float = 0.0      # obstacle fraction of the whole view (truth)
    parallax: float = 0.0        # mean over pixels of h / (H_cam - h): the relative flow excess (truth)
    texture_cover: tuple = ()    # obstacle fraction of the whole view per obstacle texture (truth)


def _central(mask: np.ndarray, wh=CENTRAL_WH) -> np.ndarray:
    H, W = mask.shape
    x0, y0 = (W - wh[0]) // 2, (H - wh[1]) // 2
    return mask[y0:y0 + wh[1], x0:x0 + wh[0]]


def simulate(renderer, flight, camera: CameraModel, rng):
    """Yield a :class:`SimFrame` for every frame of ``flight``: render, then track → derotate → fit."""
    from ..flow import CornerTracker, derotate, fit_planar_flow, integrate_rates

    tracker = CornerTracker()
    # obstacle index -> index of its texture: what appearance could at best tell apart
    names = sorted({o.texture.name for o in renderer.scenario.obstacles})
    tex_of = np.array([names.index(o.texture.name) for o in renderer.scenario.obstacles] + [len(names)])
    for i in range(flight.n_frames):
        R_ned_cam, c = camera_pose(flight.p_ned[i], flight.R_ned_body[i], camera)
        r = renderer.render(R_ned_cam, c)
        tracks = tracker.update(r.gray, float(flight.t_s[i]))
        fit = None
        if tracks.valid:
            rot = integrate_rates(flight.imu_t_s, flight.gyro_rad_s, tracks.t0_s, tracks.t1_s)
            flow = derotate(tracks, rot, camera)
            if flow.valid:
                fit = fit_planar_flow(flow.points0_px, flow.flow_px, camera, flow.dt_s, rng=rng)
        mask = r.obstacle_id >= 0
        h = np.nan_to_num(r.height_above_ground_m, nan=0.0)
        h_cam = float(flight.height_above_ground_m[i])
        par = float(np.mean(np.clip(h, 0.0, 0.95 * h_cam) / (h_cam - np.clip(h, 0.0, 0.95 * h_cam))))
        tc = np.bincount(tex_of[r.obstacle_id.ravel()], minlength=len(names) + 1)[:-1] / mask.size
        yield SimFrame(r.image, fit, mask, float(_central(mask).mean()), float(mask.mean()), par,
                       tuple(float(x) for x in tc))


def survey_passes(targets_ne, rng, *, height_m=HEIGHT_M, speed_m_s=SPEED_M_S, duration_s=PASS_S, fps=FPS):
    """Lateral passes centred near each target (north, east): random heading, sideways offset up to
    0.3 × height, so the target crosses the view."""
    from ..sim.flight import make_flight

    flights = []
    for n, e in targets_ne:
        hd = rng.uniform(0.0, 360.0)
        d = np.array([np.cos(np.radians(hd)), np.sin(np.radians(hd))])
        side = np.array([-d[1], d[0]]) * rng.uniform(-0.3, 0.3) * height_m
        start = np.array([n, e], float) - d * speed_m_s * duration_s / 2 + side
        flights.append(make_flight("lateral", height_m=height_m, speed_m_s=speed_m_s, heading_deg=hd,
                                   duration_s=duration_s, fps=fps, start_ne_m=tuple(start), rng=rng))
    return flights


def hover_flights(spots_ne, rng, *, height_m=HEIGHT_M, duration_s=HOVER_S, fps=FPS):
    from ..sim.flight import make_flight

    return [make_flight("hover", height_m=height_m, duration_s=duration_s, fps=fps, start_ne_m=tuple(s), rng=rng)
            for s in spots_ne]


def _nan_mean(x):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else None


class _Scores:
    """Accumulates one test set's per-frame results."""

    def __init__(self):
        self.eps_hat, self.eps_star, self.gated = [], [], []
        self.nb_cls, self.pred_cls, self.flow_cls = [], [], []
        self.entropy, self.entropy_nb, self.familiar = [], [], []
        self.central_hat, self.cover, self.flow_valid_eps = [], [], []
        self.full_cover, self.parallax, self.texture_cover = [], [], []

    def add(self, S, frame: SimFrame):
        from ..appearance.online import training_gate

        full = S.estimate(frame.image, window_px=None)
        central = S.estimate(frame.image)
        gate = training_gate(frame.fit, S.target, S.min_flow_px, S.min_inliers)
        self.eps_hat.append(full.roughness)
        self.eps_star.append(gate.target)
        self.gated.append(gate.ok)
        self.nb_cls.append(full.p_obstacle > 0.5 if np.isfinite(full.p_obstacle) else np.nan)
        self.pred_cls.append(full.roughness > S.threshold_)
        self.flow_cls.append(gate.target > S.threshold_ if gate.ok else np.nan)
        self.entropy.append(full.entropy_bits)
        self.entropy_nb.append(full.entropy_nb_bits)
        self.familiar.append(full.familiar_fraction)
        self.central_hat.append(central.roughness)
        self.cover.append(frame.cover)
        self.full_cover.append(frame.full_cover)
        self.parallax.append(frame.parallax)
        self.texture_cover.append(frame.texture_cover)
        fit = frame.fit
        self.flow_valid_eps.append(float(fit.roughness_px) if fit is not None and fit.valid else np.nan)

    def arrays(self):
        return {k: np.asarray(v, float) for k, v in self.__dict__.items()}

    def summary(self) -> dict:
        a = self.arrays()
        g = a["gated"] > 0
        out = {"frames": int(len(g)), "gated_frames": int(g.sum())}
        if g.sum() >= 2:
            err = a["eps_hat"][g] - a["eps_star"][g]
            rng_y = float(np.ptp(a["eps_star"][g]))
            out["nrmse"] = float(np.sqrt(np.mean(err ** 2)) / rng_y) if rng_y > 0 else None
            out["rmse_px"] = float(np.sqrt(np.mean(err ** 2)))
            out["eps_star_range_px"] = [float(a["eps_star"][g].min()), float(a["eps_star"][g].max())]
            # How predictable is ε* at all?  Least squares of ε* on the true geometry of each frame
            # (obstacle cover and parallax-weighted cover), fitted on this very set: a lower bound
            # for any frame-level predictor that knows no more than the geometry.
            Z = np.c_[a["full_cover"][g], a["parallax"][g], np.ones(int(g.sum()))]
            w, *_ = np.linalg.lstsq(Z, a["eps_star"][g], rcond=None)
            res = Z @ w - a["eps_star"][g]
            out["nrmse_geometry_oracle"] = float(np.sqrt(np.mean(res ** 2)) / rng_y) if rng_y > 0 else None
            Z1 = Z[:, [0, 2]]
            w1, *_ = np.linalg.lstsq(Z1, a["eps_star"][g], rcond=None)
            out["nrmse_cover_oracle"] = float(np.sqrt(np.mean((Z1 @ w1 - a["eps_star"][g]) ** 2)) / rng_y) if rng_y > 0 else None
            # ... and on the true cover of each obstacle texture: the best a frame-level predictor
            # that recognises every texture perfectly (but not the height within it) can do
            Zt = np.c_[a["texture_cover"][g], np.ones(int(g.sum()))]
            wt, *_ = np.linalg.lstsq(Zt, a["eps_star"][g], rcond=None)
            out["nrmse_texture_cover_oracle"] = (float(np.sqrt(np.mean((Zt @ wt - a["eps_star"][g]) ** 2)) / rng_y)
                                                 if rng_y > 0 else None)
            fc = a["flow_cls"][g]
            nb = a["nb_cls"][g]
            ok = np.isfinite(nb)
            out["nb_error_flow"] = float(np.mean(nb[ok] != fc[ok])) if ok.any() else None
        nb, pc = a["nb_cls"], a["pred_cls"]
        ok = np.isfinite(nb)
        out["nb_error"] = float(np.mean(nb[ok] != pc[ok])) if ok.any() else None
        out["obstacle_class_fraction"] = float(np.mean(pc[ok])) if ok.any() else None
        out["entropy_mean"] = _nan_mean(a["entropy"])
        out["entropy_nb_mean"] = _nan_mean(a["entropy_nb"])
        out["familiar_fraction_mean"] = _nan_mean(a["familiar"])
        return out


def add_arguments(parser) -> None:
    parser.add_argument("--seed", type=int, default=0, help="seed of flights, noise and sampling (default 0)")
    parser.add_argument("--quick", action="store_true",
                        help="a small subset (for smoke tests): fewer passes; figures are not comparable")
    parser.add_argument("--regressor", choices=("linear", "knn"), default="linear",
                        help="learner f(q) (default linear: ridge with GCV on a bounded buffer)")
    parser.add_argument("--color", choices=("yuv", "gray"), default="yuv", help="texton colour mode (default yuv)")
    parser.add_argument("--pyramid-level", type=int, default=1,
                        help="image pyramid level of the patches (default 1 = half resolution)")
    parser.add_argument("--chroma-scale", type=float, default=4.0,
                        help="chroma difference worth one texton feature unit (default 4)")
    parser.add_argument("--n-textons", type=int, default=30, help="texton dictionary size (default 30, at most 1024)")
    parser.add_argument("--n-patches", type=int, default=100,
                        help="random patches per frame: dictionary updates and the learner's buffer "
                             "(and the histograms, with --histogram-stride 0) (default 100)")
    parser.add_argument("--brightness-scale", type=_positive_or_none, default=3.0,
                        help="grey levels of patch brightness worth one texton feature unit; 'none' "
                             "normalises brightness away as the paper (default 3)")
    parser.add_argument("--nb-var-smoothing", type=float, default=None,
                        help="Naive Bayes: fraction of the largest feature variance added to every "
                             "variance (default: AppearanceSSL's, 1e-9)")
    parser.add_argument("--nb-plain", action="store_true",
                        help="a plain Naive Bayes, for comparison: the bins as they are, one variance per class "
                             "(AppearanceSSL nb_decorrelate=False, classifier tied_variance=False)")
    parser.add_argument("--histogram-stride", type=int, default=4,
                        help="texton histograms from every patch on a grid of this step (px of the "
                             "pyramid level); 0 = from --n-patches random patches, as the paper (default 4)")


def _positive_or_none(text: str):
    if text.lower() == "none":
        return None
    v = float(text)
    if not v > 0:
        raise ValueError(f"expected a positive number or 'none', got {text!r}")
    return v


def run(args) -> dict:
    from ..appearance.online import NOVELTY_QUANTILE, AppearanceSSL, training_gate
    from ..appearance.regression import make_regressor
    from ..appearance.textons import TextonDictionary
    from ..sim.render import Renderer
    from ..sim.scenario import load_scenario

    t_start = time.monotonic()
    rng = np.random.default_rng(args.seed)
    camera = CameraModel.default()
    e1 = load_scenario("obstacle_field")
    e2 = load_scenario("obstacle_field_e2")
    ob1 = [(o.north_m, o.east_m) for o in e1.obstacles]
    ob2 = [(o.north_m, o.east_m) for o in e2.obstacles]
    quick = bool(getattr(args, "quick", False))

    # --- flight plans (all seeded) ----------------------------------------------------------------
    learn_targets = [ob1[i] for i in rng.permutation(len(ob1))[: 12 if quick else len(ob1)]] + list(CLEAR_SPOTS_E1[:3 if quick else 5])
    test_idx = rng.permutation(len(ob1))[: 6 if quick else len(ob1)]
    test_targets = [ob1[i] for i in test_idx] + list(CLEAR_SPOTS_E1[5:6 if quick else 8])
    # every obstacle, as the test passes: a random 14 of the 39 made hover_auc a property of the
    # draw (how many 0.3-0.8 m decks it took) more than of the model
    # (the draw is made either way, so that the later flights of a seed stay what they were)
    hover_draw = rng.choice(len(ob1), 4 if quick else 14, replace=False)
    hover_idx = hover_draw if quick else np.arange(len(ob1))
    hover_spots = [ob1[i] for i in hover_idx] + list(CLEAR_SPOTS_E1[: 4 if quick else 14])
    e2_idx = rng.choice(len(ob2), 4 if quick else 12, replace=False)
    e2_targets = [ob2[i] for i in e2_idx] + list(CLEAR_SPOTS_E2[: 1 if quick else 3])
    plans = {
        "learn": survey_passes(learn_targets, rng),
        "test": survey_passes(test_targets, rng, duration_s=TEST_PASS_S),
        "hover": hover_flights(hover_spots, rng),
        "e2": survey_passes(e2_targets, rng),
    }
    r1 = Renderer(e1, camera, rng=np.random.default_rng(args.seed + 1))
    r2 = Renderer(e2, camera, rng=np.random.default_rng(args.seed + 2))
    fit_rng = np.random.default_rng(args.seed + 3)

    def frames(name, renderer):
        for flight in progress(plans[name], label=f"{name} flights"):
            yield from simulate(renderer, flight, camera, fit_rng)

    # --- learning in E1 ---------------------------------------------------------------------------
    D = TextonDictionary(color=args.color, chroma_scale=float(getattr(args, "chroma_scale", 4.0)), pyramid_level=args.pyramid_level,
                         n_textons=int(getattr(args, "n_textons", 30)), n_patches=int(getattr(args, "n_patches", 100)),
                         brightness_scale=getattr(args, "brightness_scale", 3.0),
                         novelty_quantile=NOVELTY_QUANTILE,
                         rng=np.random.default_rng(args.seed + 4))
    stride = int(getattr(args, "histogram_stride", 4))
    plain = bool(getattr(args, "nb_plain", False))
    var_smoothing = getattr(args, "nb_var_smoothing", None)
    nb = None                                  # AppearanceSSL's default classifier
    if plain or var_smoothing is not None:
        from ..appearance.uncertainty import TextonNaiveBayes
        kw = {} if var_smoothing is None else {"var_smoothing": float(var_smoothing)}  # else the class's default
        nb = TextonNaiveBayes(kind="gaussian", tied_variance=not plain, **kw)
    S = AppearanceSSL(D, make_regressor(args.regressor), nb, histogram_stride_px=stride if stride > 0 else None,
                      nb_decorrelate=not plain)
    n_learn = n_trained = 0
    frozen_at = None
    appearance_ms = []
    hold_rng = np.random.default_rng(args.seed + 5)
    held = []          # (image, ε*) of the withheld frames
    for fr in frames("learn", r1):
        gate = training_gate(fr.fit, S.target, S.min_flow_px, S.min_inliers)
        if gate.ok and hold_rng.random() < HOLDOUT_FRACTION:
            # withheld from the learners (the dictionary may still see its patches, unlabelled)
            held.append((fr.image, gate.target))
            S.update(fr.image, None)
            n_learn += 1
            continue
        t0 = time.perf_counter()
        est = S.update(fr.image, fr.fit)
        appearance_ms.append((time.perf_counter() - t0) * 1e3)
        n_learn += 1
        n_trained += est.trained
        if frozen_at is None and getattr(D, "frozen_", False):
            frozen_at = n_learn
    if not S.fitted:
        raise RuntimeError(f"the learner was never fitted: {n_trained} trustworthy frames of {n_learn}, "
                           f"dictionary frozen={getattr(D, 'frozen_', False)}")
    S.learning_ = False
    info(f"learned on {n_trained}/{n_learn} frames; dictionary frozen at frame {frozen_at} "
         f"({D.freeze_reason_}), version {D.version_}; eps_th={S.threshold_:.3f}")

    # --- the paper's protocol: random held-out frames of the learning flights ----------------------
    Hh = np.stack([S.estimate(img, window_px=None).histogram for img, _ in held])
    yh = np.array([y for _, y in held])
    eh = S.regressor.predict(Hh)
    nrmse_random = float(np.sqrt(np.mean((eh - yh) ** 2)) / np.ptp(yh)) if np.ptp(yh) > 0 else None
    nb_random = float(np.mean((S.classifier.predict_proba(S.nb_features(Hh))[:, 1] > 0.5) != (eh > S.threshold_)))

    # --- tests ------------------------------------------------------------------------------------
    inter = union = 0
    sets = {}
    for name, renderer in (("test", r1), ("hover", r1), ("e2", r2)):
        sc = _Scores()
        for k, fr in enumerate(frames(name, renderer)):
            sc.add(S, fr)
            if name in ("test", "hover") and k % MAP_EVERY == 0:
                m = S.obstacle_mask(fr.image)
                inter += int(np.count_nonzero(m & fr.obstacle_mask))
                union += int(np.count_nonzero(m | fr.obstacle_mask))
        sets[name] = sc
    test, hover, e2s = (sets[k].summary() for k in ("test", "hover", "e2"))
    ha = sets["hover"].arrays()
    hover_lab = ha["cover"] > COVER_MIN
    reg = S.regressor
    return {
        "nrmse_test": test.get("nrmse"),
        "hover_auc": roc_auc(hover_lab, ha["central_hat"]),
        "hover_auc_flow": roc_auc(hover_lab, ha["flow_valid_eps"]),
        "hover_flow_valid_fraction": float(np.mean(np.isfinite(ha["flow_valid_eps"]))),
        "map_iou": inter / union if union else None,
        "nb_error_e1": test["nb_error"],
        "nb_error_e2": e2s["nb_error"],
        "nb_error_e1_flow": test.get("nb_error_flow"),
        "nb_error_e2_flow": e2s.get("nb_error_flow"),
        "entropy_mean_e1": test["entropy_mean"],
        "entropy_mean_e2": e2s["entropy_mean"],
        "entropy_nb_mean_e1": test["entropy_nb_mean"],
        "entropy_nb_mean_e2": e2s["entropy_nb_mean"],
        "familiar_fraction_e1": test["familiar_fraction_mean"],
        "familiar_fraction_e2": e2s["familiar_fraction_mean"],
        "nrmse_e2": e2s.get("nrmse"),
        "nrmse_test_random_frames": nrmse_random,
        "nb_error_e1_random_frames": nb_random,
        "nrmse_test_cover_oracle": test.get("nrmse_cover_oracle"),
        "nrmse_test_geometry_oracle": test.get("nrmse_geometry_oracle"),
        "nrmse_test_texture_cover_oracle": test.get("nrmse_texture_cover_oracle"),
        "rmse_test_px": test.get("rmse_px"),
        "eps_star_range_test_px": test.get("eps_star_range_px"),
        "threshold_px": S.threshold_,
        "learner": {"kind": type(reg).__name__, "heldout_nrmse": getattr(reg, "heldout_nrmse_", None),
                    "heldout_rmse_px": getattr(reg, "heldout_rmse_", None), "alpha": getattr(reg, "alpha_", None)},
        "dictionary": {"method": D.method, "color": D.color, "n_textons": D.n_textons, "patch_px": D.patch_px,
                       "brightness_scale": D.brightness_scale, "chroma_scale": D.chroma_scale,
                       "histogram_stride_px": S.histogram_stride_px,
                       "pyramid_level": D.pyramid_level, "frozen": bool(D.frozen_), "freeze_reason": D.freeze_reason_,
                       "frozen_at_frame": frozen_at, "version": D.version_, "patches_seen": D.n_patches_seen_},
        "frames": {"learn": n_learn, "trained": n_trained, "held_out_random": len(held), "test": test["frames"],
                   "test_gated": test["gated_frames"],
                   "hover": hover["frames"], "hover_positive": int(hover_lab.sum()), "e2": e2s["frames"]},
        "appearance_update_ms_median": float(np.median(appearance_ms)),
        "setup": {"height_m": HEIGHT_M, "speed_m_s": SPEED_M_S, "fps": FPS, "target": S.target,
                  "min_flow_px": S.min_flow_px, "cover_min": COVER_MIN, "seed": args.seed, "quick": quick},
        "runtime_s": time.monotonic() - t_start,
    }
