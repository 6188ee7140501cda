"""Choosing the classifier's parameters on labelled training images only (cross-validation).

What is chosen, and by what, in this order (each step on top of the previous one's choice):

1. the world model: D-Fusion merge radius R and the number of Gaussians kept per label, by the J
   of the world model alone (nearest Gaussian, no MRF); the MRF then runs on that same world
   model, so "mrf vs world_model" measures what the MRF adds and nothing else;
2. the MRF's coupling weight β, edge constant c (paper eq. 7), weighting (the paper's one vote
   per superpixel, or area-weighted) and obstacle bias b (the threshold on the appearance
   evidence, ``SurfaceParams.obstacle_bias``), by the J of the graph-cut result;
3. the motion cue, on top of that MRF. Default (``motion_weight="bayes"``): the log-likelihood
   ratio L_i of (ζ', o) learnt from the labelled regions (:mod:`motion_model`; in the CV fitted on
   the other folds, like the world model) enters at its Bayes weight, h_i += L_i / 2 (κ_m = 1),
   with everything else as in step 2, and nothing is chosen: the appearance field π_i λ_i is
   already on the scale of half a log-odds (a logistic fit of the held-out region labels on it
   has slope 2.0–2.4 per unit, i.e. 1.0–1.2 in the field's units), so adding an independent cue's
   half log-ratio is what Bayes says, and a weight chosen by CV can only learn what the training
   images show (in the corridor, where appearance never fails on them, it chose κ = 0).
   ``motion_weight="cv"`` is the older alternative: fixed weights κ_g (agreement) and κ_o
   (textured disagreement), or κ_m times the learnt ratio, with β again, by CV J (κ = 0, the
   appearance-only MRF, is a candidate);
Score: Youden's J = mean over images of the ground TPR minus mean over images of the ground FPR
(images without obstacle pixels have no FPR and are left out of its mean), the statistic the
evaluation reports (as Low & Manzanera's Table I). Each image is classified by a world model
fitted on the *other* folds (interleaved folds), so no image scores a model that has seen it.
Candidates whose J is within ``TIE_J`` (0.001) of the best are ties, and ties go to the candidate
listed first in the grid (grids run from the least to the most: κ = 0 first, so a motion weight
is only taken when it gains more than that on the training images), for R to the larger (fewer
Gaussians). A difference of 0.1 % of J over 25 images is not evidence of anything.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .gaussians import GaussianSet
from .motion_model import MotionLikelihood
from .mrf import energy, gibbs_anneal, solve_graphcut
from .pipeline import RegionFrame, SurfaceParams, labelled_gaussians, mrf_problem
from .world_model import GROUND, OBSTACLE, WorldModel

__all__ = ["TIE_J", "best_within_tie", "Selection", "image_counts", "summarise", "held_out_classifications", "select_parameters",
           "select_annealing", "BETAS", "EDGE_CS", "BIASES", "KAPPAS_OBSTACLE", "KAPPAS_GROUND", "KAPPAS_MOTION", "SCHEDULES"]

#: J differences below this are ties (see the module notes)
TIE_J = 1e-3
#: default grids (energy units, 1 / (grey levels / px))
BETAS = (0.125, 0.25, 0.5, 1.0, 2.0, 4.0)
EDGE_CS = (0.0, 0.025, 0.05, 0.1, 0.2)
#: obstacle bias b (energy units per mean-sized region; 0 first, so ties keep the unbiased field)
BIASES = (0.0, 0.125, 0.25, 0.5, 1.0)
KAPPAS_OBSTACLE = (0.0, 1.0, 2.0, 4.0, 8.0, 16.0)
KAPPAS_GROUND = (0.0, 1.0)
KAPPAS_MOTION = (0.25, 0.5, 1.0, 2.0, 4.0)
#: (t_start, t_end, sweeps) candidates of the Gibbs annealing
SCHEDULES = ((0.5, 0.02, 60), (1.0, 0.02, 60), (2.0, 0.02, 60), (4.0, 0.02, 60), (8.0, 0.02, 60))


@dataclass(frozen=True)
class Selection:
    """Parameters chosen by cross-validation and the scores behind them.

    Attributes
    ----------
    radius, max_per_label : the world model's merge radius R and Gaussians kept per label (the
        MRF, with and without the motion cue, runs on that same world model).
    params : SurfaceParams with the chosen weighting, β, c, b (and the motion weights when motion
        cues were given).
    scores : JSON-able {"world_model": {"R,max_per_label": J}, "mrf": {"weighting,beta,c,bias": J},
        "mrf_motion": {"kappa...,beta": J}}.
    cv_J : {method: J of the chosen candidate}.
    motion_model : MotionLikelihood fitted on all the training images' valid motion cues (None
        without motion cues); used when ``params.kappa_motion`` > 0.
    mrf_params : the appearance MRF's parameters (step 2; ``params`` may have another β, chosen
        with the motion terms).
    """

    radius: float
    max_per_label: int
    params: SurfaceParams
    scores: dict
    cv_J: dict
    motion_model: MotionLikelihood | None = None
    mrf_params: SurfaceParams | None = None


def image_counts(pred: np.ndarray, truth: np.ndarray) -> tuple[int, int, int, int]:
    """(tp, fp, P, N) of one image: ground pixels called ground, non-ground called ground, and the
    numbers of ground and non-ground pixels (``pred``, ``truth``: (H, W) bool, True = ground)."""
    pred = np.asarray(pred, bool)
    truth = np.asarray(truth, bool)
    P = int(np.count_nonzero(truth))
    return int(np.count_nonzero(pred & truth)), int(np.count_nonzero(pred & ~truth)), P, int(truth.size - P)


def summarise(counts) -> dict:
    """Per-image-mean TPR and FPR (the paper's Table I), their J, and the pooled pixel rates.

    ``counts`` : sequence of (tp, fp, P, N). An image without non-ground pixels has no FPR and is left
    out of the FPR mean; one without ground pixels likewise for the TPR.
    """
    c = np.asarray(counts, dtype=np.float64).reshape(-1, 4)
    with np.errstate(invalid="ignore", divide="ignore"):
        tpr_i = np.where(c[:, 2] > 0, c[:, 0] / c[:, 2], np.nan)
        fpr_i = np.where(c[:, 3] > 0, c[:, 1] / c[:, 3], np.nan)
    tpr = float(np.nanmean(tpr_i)) if np.isfinite(tpr_i).any() else float("nan")
    fpr = float(np.nanmean(fpr_i)) if np.isfinite(fpr_i).any() else 0.0
    P, N = c[:, 2].sum(), c[:, 3].sum()
    tpr_p = float(c[:, 0].sum() / P) if P else float("nan")
    fpr_p = float(c[:, 1].sum() / N) if N else 0.0
    return {"tpr": tpr, "fpr": fpr, "J": tpr - fpr, "tpr_pooled": tpr_p, "fpr_pooled": fpr_p,
            "J_pooled": tpr_p - fpr_p, "n_images": int(len(c))}


def best_within_tie(scores: dict, tiebreak=None):
    """The key of the best score: the first in order (or by ``tiebreak``, larger first) among those
    within TIE_J of the maximum."""
    top = max(scores.values())
    near = [k for k in scores if scores[k] >= top - TIE_J]
    return max(near, key=tiebreak) if tiebreak else near[0]


def _J(preds, masks) -> float:
    return summarise([image_counts(p, m) for p, m in zip(preds, masks)])["J"]


def _folds(n: int, k: int, fold_of=None) -> list[list[int]]:
    """Image indices per fold: interleaved (image i in fold i mod k), or by ``fold_of`` (one label per image)."""
    if fold_of is not None:
        f = np.asarray(fold_of)
        if f.shape != (n,):
            raise ValueError(f"fold_of must have one entry per image ({n}), got shape {f.shape}")
        return [list(np.flatnonzero(f == v)) for v in np.unique(f)]
    k = max(1, min(k, n))
    return [list(range(j, n, k)) for j in range(k)]


def held_out_classifications(frames, masks, radii, model_kw: dict | None = None, n_folds: int = 3, labelled=None,
                             caps=(64,), fold_of=None):
    """World-model classifications of every training image by a model fitted on the other folds.

    Parameters
    ----------
    frames : sequence of RegionFrame; masks : matching (H, W) bool ground truth.
    radii : merge radii R to try; caps : ``max_per_label`` values to try (one D-Fusion per R and
        fold, pruned to each cap: pruning is D-Fusion's last step).
    labelled : optional precomputed ``labelled_gaussians`` of every frame.
    fold_of : optional fold label per image (e.g. spatial blocks); default ``n_folds`` interleaved folds.

    Returns
    -------
    {(R, cap): [Classification of frame i]} (with one fold, each image is classified by the model
    of all images, itself included).
    """
    frames, masks = list(frames), list(masks)
    model_kw = {k: v for k, v in (model_kw or {}).items() if k not in ("merge_radius", "max_per_label")}
    labelled = labelled or [labelled_gaussians(f, m) for f, m in zip(frames, masks)]
    folds = _folds(len(frames), n_folds, fold_of)
    caps = sorted({int(c) for c in caps})
    out = {(float(R), c): [None] * len(frames) for R in radii for c in caps}
    for R in radii:
        for j, held in enumerate(folds):
            rest = [i for f in folds[:j] + folds[j + 1:] for i in f] or held
            big = WorldModel(merge_radius=R, max_per_label=caps[-1], **model_kw).fit(
                GaussianSet.concat([labelled[i][0] for i in rest]), np.concatenate([labelled[i][1] for i in rest]))
            for c in caps:
                wm = big if c == caps[-1] else big.pruned(c)
                for i in held:
                    out[(float(R), c)][i] = wm.classify(frames[i].means)
    return out


def _wm_mask(frame: RegionFrame, cls) -> np.ndarray:
    return (np.where(cls.label != 0, cls.label, OBSTACLE) == GROUND)[frame.superpixels.labels]


def _mrf_mask(frame: RegionFrame, cls, params: SurfaceParams, motion=None, motion_model=None) -> np.ndarray:
    return (solve_graphcut(mrf_problem(frame, cls, params, motion, motion_model)) == GROUND)[frame.superpixels.labels]


def select_parameters(frames, masks, motions=None, *, radii=(1.0, 2.0), caps=(64,), weightings=("area",), betas=BETAS, edge_cs=EDGE_CS,
                      biases=BIASES, motion_weight: str = "bayes",
                      kappas_obstacle=KAPPAS_OBSTACLE, kappas_ground=KAPPAS_GROUND, kappas_motion=KAPPAS_MOTION,
                      joint_beta: bool = True, params: SurfaceParams | None = None,
                      model_kw: dict | None = None, n_folds: int = 3, labelled=None, fold_of=None) -> Selection:
    """Choose R (world model; MRF), β, c, b (and, with ``motion_weight="cv"``, the motion weights) by
    cross-validated J on training images.

    Parameters
    ----------
    frames, masks : labelled training images (RegionFrame, (H, W) bool ground truth).
    motions : optional matching MotionCue per frame (None entries or invalid cues: no motion term);
        without them κ is not chosen and keeps the value in ``params``.
    radii, caps, weightings, betas, edge_cs, biases : candidate grids (caps: the world model's
        ``max_per_label``; weightings: SurfaceParams.weighting; biases: SurfaceParams.obstacle_bias).
    motion_weight : "bayes" (the learnt ratio at κ_m = 1 on the step-2 MRF, nothing chosen) or "cv"
        (the weights below, by CV J).
    kappas_obstacle, kappas_ground, kappas_motion : ``motion_weight="cv"`` only: candidate fixed
        weights and weights of the learnt ratio (empty to leave it out).
    joint_beta : ``motion_weight="cv"`` only: choose β again (over ``betas``) jointly with the
        motion weights; False keeps the appearance MRF's β.
    params : the other parameters (default SurfaceParams()).
    n_folds, fold_of : the folds (see :func:`held_out_classifications`): ``fold_of`` gives each image's
        fold (spatially blocked folds), else ``n_folds`` interleaved ones.
    """
    frames, masks = list(frames), list(masks)
    if not frames or len(frames) != len(masks):
        raise ValueError(f"need as many masks as frames (and at least one), got {len(frames)} and {len(masks)}")
    if not (len(radii) and len(betas) and len(edge_cs) and len(biases)):
        raise ValueError("radii, betas, edge_cs and biases must be non-empty")
    if motion_weight not in ("bayes", "cv"):
        raise ValueError(f"motion_weight must be 'bayes' or 'cv', got {motion_weight!r}")
    p0 = params or SurfaceParams()
    held = held_out_classifications(frames, masks, radii, model_kw, n_folds, labelled, caps, fold_of)

    # 1. world model alone: (R, cap); ties → larger R, then fewer Gaussians
    s_wm = {key: _J([_wm_mask(f, c) for f, c in zip(frames, cls)], masks) for key, cls in held.items()}
    R_wm, cap_wm = best_within_tie(s_wm, tiebreak=lambda k: (k[0], -k[1]))

    # 2. the MRF on top of that world model: (weighting, β, c, b)
    cls_best = held[(R_wm, cap_wm)]
    s_mrf = {}
    for wt in weightings:
        for b in betas:
            for c in edge_cs:
                for bias in biases:
                    p = replace(p0, beta=float(b), edge_c=float(c), weighting=wt, obstacle_bias=float(bias))
                    s_mrf[(wt, float(b), float(c), float(bias))] = _J([_mrf_mask(f, k, p) for f, k in zip(frames, cls_best)], masks)
    wt_m, b_m, c_m, bias_m = best_within_tie(s_mrf)
    p_m = replace(p0, beta=b_m, edge_c=c_m, weighting=wt_m, obstacle_bias=bias_m)
    p_mrf = p_m

    # 3. the motion weights, with everything else fixed
    s_mot = {}
    motion_model = None
    cv = {"world_model": s_wm[(R_wm, cap_wm)], "mrf": s_mrf[(wt_m, b_m, c_m, bias_m)]}
    if motions is not None:
        motions = list(motions)
        if len(motions) != len(frames):
            raise ValueError(f"got {len(motions)} motion cues for {len(frames)} frames")
    if motions is not None and motion_weight == "bayes":
        fold_models = _fold_motion_models(frames, masks, motions, n_folds, fold_of)
        p_m = replace(p_mrf, kappa_ground=0.0, kappa_obstacle=0.0, kappa_motion=1.0)
        if any(m is not None for m in fold_models):
            s_mot[("llr", 1.0, b_m)] = _J([_mrf_mask(f, k, p_m, m, mm) for f, k, m, mm in
                                           zip(frames, cls_best, motions, fold_models)], masks)
            cv["mrf_motion"] = s_mot[("llr", 1.0, b_m)]
    elif motions is not None:
        # β again with the motion term: the smoothing that suits a field depends on how strong and
        # how reliable the field is (the MRF's own β is the first candidate, so ties keep it)
        mbetas = [b_m] + [float(b) for b in (betas if joint_beta else ()) if float(b) != b_m]
        for ko in kappas_obstacle:
            for kg in kappas_ground:
                for b in (mbetas if (kg or ko) else [b_m]):
                    p = replace(p_m, kappa_ground=float(kg), kappa_obstacle=float(ko), beta=b)
                    s_mot[(float(kg), float(ko), b)] = _J([_mrf_mask(f, k, p, m) for f, k, m in zip(frames, cls_best, motions)], masks)
        # the learnt log-likelihood ratio: per fold, fitted on the other folds' labelled regions
        fold_models = _fold_motion_models(frames, masks, motions, n_folds, fold_of)
        for km in (kappas_motion if any(m is not None for m in fold_models) else ()):
            for b in mbetas:
                p = replace(p_m, kappa_ground=0.0, kappa_obstacle=0.0, kappa_motion=float(km), beta=b)
                s_mot[("llr", float(km), b)] = _J([_mrf_mask(f, k, p, m, mm) for f, k, m, mm in
                                                   zip(frames, cls_best, motions, fold_models)], masks)
        best = best_within_tie(s_mot)
        if best[0] == "llr":
            p_m = replace(p_m, kappa_ground=0.0, kappa_obstacle=0.0, kappa_motion=best[1], beta=best[2])
        else:
            p_m = replace(p_m, kappa_ground=best[0], kappa_obstacle=best[1], kappa_motion=0.0, beta=best[2])
        cv["mrf_motion"] = s_mot[best]
    if motions is not None and any(m is not None and m.valid for m in motions):
        # the classifier's own: fitted on all the training images' valid cues
        motion_model = MotionLikelihood().fit_frames(frames, masks, motions)
    scores = {
        "world_model": {f"R={R:g},max_per_label={cap}": v for (R, cap), v in s_wm.items()},
        "mrf": {f"weighting={wt},beta={b:g},c={c:g},bias={bi:g}": v for (wt, b, c, bi), v in s_mrf.items()},
        "mrf_motion": {(f"kappa_motion={k[1]:g},beta={k[2]:g}" if k[0] == "llr" else
                        f"kappa_ground={k[0]:g},kappa_obstacle={k[1]:g},beta={k[2]:g}"): v for k, v in s_mot.items()},
    }
    return Selection(radius=float(R_wm), max_per_label=int(cap_wm), params=p_m, scores=scores, cv_J=cv, motion_model=motion_model,
                     mrf_params=p_mrf)


def _fold_motion_models(frames, masks, motions, n_folds, fold_of):
    """Per image, the MotionLikelihood fitted on the other folds' labelled regions (None where
    those folds have no valid cue)."""
    folds = _folds(len(frames), n_folds, fold_of)
    out = [None] * len(frames)
    for j, held_idx in enumerate(folds):
        rest = [i for f in folds[:j] + folds[j + 1:] for i in f] or held_idx
        if any(motions[i] is not None and motions[i].valid for i in rest):
            mm = MotionLikelihood().fit_frames([frames[i] for i in rest], [masks[i] for i in rest], [motions[i] for i in rest])
            for i in held_idx:
                out[i] = mm
    return out


def select_annealing(problems, starts, schedules=SCHEDULES, rng=None):
    """The Gibbs schedule reaching the lowest energies on training problems.

    Parameters
    ----------
    problems : sequence of MRFProblem; starts : matching initial labellings (the world model's λ).
    schedules : candidate (t_start, t_end, n_sweeps).

    Returns
    -------
    ((t_start, t_end, n_sweeps), {schedule: mean relative excess energy}); the excess of a
    problem is (E_gibbs - E_min) / max(|E_min|, 1e-12), E_min by graph cut.
    """
    rng = np.random.default_rng(rng)
    problems, starts = list(problems), list(starts)
    e_min = [energy(p, solve_graphcut(p)) for p in problems]
    table = {}
    for sch in schedules:
        t0, t1, n = sch
        ex = [(gibbs_anneal(p, y0, rng=rng, n_sweeps=int(n), t_start=t0, t_end=t1)[1] - e) / max(abs(e), 1e-12)
              for p, y0, e in zip(problems, starts, e_min)]
        table[tuple(sch)] = float(np.mean(ex)) if ex else 0.0
    best = min(table, key=lambda k: (round(table[k], 12), list(table).index(k)))
    return best, {f"t_start={a:g},t_end={b:g},sweeps={c:d}": v for (a, b, c), v in table.items()}
