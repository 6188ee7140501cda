"""`mav-ssl eval surfaces`: traversable-surface classification on two rendered scenarios.

For each scenario (``landing_field_surfaces``: downward MAV camera at 3–8 m, views stratified over
each half of the field; ``corridor``: forward-looking camera 0.4 m above the floor of an indoor
corridor) 25 training and 25 test images are rendered, each with the next frame of the motion (for
the motion cue) and the renderer's ground truth (``obstacle_id == -1`` is ground). Reported per
method, on training and test images, as the paper's Table I: mean over images of the ground
true-positive rate (ground pixels called ground / ground pixels) and false-positive rate
(non-ground pixels called ground / non-ground pixels), their difference J (Youden), and the
pooled pixel rates. "Beats" is decided on J.

Every parameter is chosen on the training images only (:mod:`mav_ssl.surfaces.selection`,
3-fold cross-validation): the segmentation's k (each candidate runs the whole selection, the best
MRF CV J is kept); the world model's merge radius; then the MRF's weighting, β, c and obstacle bias
on that world model; the motion cue enters at its Bayes weight (learnt log-likelihood ratio / 2,
nothing chosen); and the Gibbs annealing schedule by the energy it reaches on 8 training images. The test images are used for the figures and nothing else.

Methods: ``world_model`` (nearest Gaussian, no MRF), ``mrf`` (graph cut), ``mrf_gibbs`` (the
paper's annealed Gibbs sampler on the same energy), ``mrf_motion`` (with the ground-plane motion
cue ζ), ``self_supervised`` (world model built from 2 labelled training images and then taught by
the confident motion cue on the 25 training frame pairs, no other labels; the library's default
MRF parameters; classified with the motion cue). Also: graph cut vs the Gibbs sampler's energy on
every image, the FOE check's acceptance, and the classifier's frame rate at 320×240 on one thread
(wall clock and thread CPU time). ``--seeds`` repeats everything per seed and reports the spread.

Motion cue: landing field — CornerTracker → derotate (ideal gyro: the true attitude change) →
fit_planar_flow (linear), checked against telemetry's ventral flow (velocity with 2 % error,
height) so that a box top that won RANSAC is not taken for the ground → predicted ground motion;
corridor — wheel odometry (with 1 % scale noise) → ground homography. In the corridor 3 of every
25 pairs have an unmodelled 1.5° pitch bump between the frames that the odometry does not know;
the FOE check is expected to reject them.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..camera import CameraModel
from ..geometry import euler_to_R

__all__ = ["add_arguments", "run", "FramePair", "make_pairs", "forward_camera", "motion_for_pair", "evaluate"]

SCENARIOS = ("landing_field_surfaces", "corridor")


def _log(msg: str) -> None:
    try:
        from .. import progress  # type: ignore

        progress.info(msg)  # pragma: no cover - depends on the lead's module
    except Exception:
        print(msg, file=sys.stderr, flush=True)


def forward_camera(pitch_down_deg: float = 12.0, hfov_deg: float = 60.0) -> CameraModel:
    """Forward-looking 320×240 robot camera: optical axis along body x, pitched down."""
    th = np.radians(pitch_down_deg)
    # columns: camera x = body right; camera y = down/back; camera z = forward and down
    R_body_cam = np.array([[0.0, -np.sin(th), np.cos(th)], [1.0, 0.0, 0.0], [0.0, np.cos(th), np.sin(th)]])
    return CameraModel.from_fov(320, 240, hfov_deg, R_body_cam=R_body_cam)


@dataclass(frozen=True, eq=False)
class FramePair:
    """One evaluation image (frame 0), the next frame, poses and ground truth.

    Attributes
    ----------
    image0, image1 : (H, W, 3) uint8 BGR; gray0, gray1 : (H, W) uint8.
    ground0 : (H, W) bool, true ground pixels of frame 0 (obstacle_id == -1).
    ground1_flow : (H, W, 2) float32, true image motion of frame-0 ground pixels into frame 1
        (NaN elsewhere), from the renderer's hit points.
    R_ned_cam0, c_ned0, R_ned_cam1, c_ned1 : true camera poses.
    R_ned_cam1_odo, c_ned1_odo : frame 1's pose as the odometry/telemetry reports it.
    t0_s, t1_s : frame times.
    north_deg0 : downward camera: direction of world north in frame 0 as the autopilot's attitude
        gives it (true heading + N(0, 3°) heading error), to steer the Gabor bank; None for the
        forward robot camera.
    """

    image0: np.ndarray
    image1: np.ndarray
    gray0: np.ndarray
    gray1: np.ndarray
    ground0: np.ndarray
    ground1_flow: np.ndarray
    R_ned_cam0: np.ndarray
    c_ned0: np.ndarray
    R_ned_cam1: np.ndarray
    c_ned1: np.ndarray
    R_ned_cam1_odo: np.ndarray
    c_ned1_odo: np.ndarray
    t0_s: float
    t1_s: float
    north_deg0: float | None = None


#: heading error of the autopilot's attitude estimate (degrees, 1 σ): magnetometer/EKF yaw
HEADING_ERROR_DEG = 3.0


def _true_flow(res0, camera, R1, c1) -> np.ndarray:
    pts = res0.points_ned.reshape(-1, 3).astype(np.float64)
    ok = (res0.obstacle_id.ravel() == -1) & np.all(np.isfinite(pts), 1)
    uv1 = np.full((pts.shape[0], 2), np.nan)
    if ok.any():
        uv, front = camera.project_ned(pts[ok], R1, c1)
        uv1[ok] = np.where(front[:, None], uv, np.nan)
    H, W = res0.obstacle_id.shape
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    return (uv1.reshape(H, W, 2) - np.stack([u, v], -1)).astype(np.float32)


def _draw_pose(scenario_name: str, split: str, k: int, rng, n: int = 25) -> dict:
    """Frame-0 and frame-1 poses (true and as odometry/telemetry reports frame 1) of pair ``k`` of ``n``.

    Landing field: the views are stratified, one per cell of a g×g grid over the split's half of
    the field (g = ceil(sqrt(n))), so that the images cover its surfaces as a calibration set
    should rather than by the luck of the draw.
    """
    if scenario_name == "corridor":
        north = rng.uniform(1.0, 13.0) if split == "train" else rng.uniform(23.0, 35.0)
        p0 = np.array([north, rng.uniform(-0.3, 0.3), -0.4])
        yaw = np.radians(rng.uniform(-6, 6))
        Rb0 = euler_to_R(np.radians(rng.uniform(-0.5, 0.5)), np.radians(rng.uniform(-0.5, 0.5)), yaw)
        step = 0.08  # m forward between the frames
        p1 = p0 + step * np.array([np.cos(yaw), np.sin(yaw), 0.0])
        Rb1 = Rb0.copy()
        # odometry: 1 % scale error; no knowledge of bumps
        p1_odo = p0 + (p1 - p0) * (1.0 + rng.normal(0, 0.01))
        Rb1_odo = Rb0
        if k % 8 == 7:  # an unmodelled bump: 1.5° of pitch between the frames
            Rb1 = Rb0 @ euler_to_R(0.0, np.radians(1.5), 0.0)
        return dict(p0=p0, Rb0=Rb0, p1=p1, Rb1=Rb1, p1_odo=p1_odo, Rb1_odo=Rb1_odo, dt=0.1, h=None)
    g = int(np.ceil(np.sqrt(max(n, 1))))
    i_n, i_e = divmod(k % (g * g), g)
    n0, n1 = (-21.0, -4.0) if split == "train" else (4.0, 21.0)
    north = n0 + (n1 - n0) * (i_n + rng.uniform()) / g
    east = -10.0 + 20.0 * (i_e + rng.uniform()) / g
    h = rng.uniform(3.0, 8.0)
    p0 = np.array([north, east, -h])
    Rb0 = euler_to_R(np.radians(rng.uniform(-3, 3)), np.radians(rng.uniform(-3, 3)), np.radians(rng.uniform(0, 360)))
    ang = rng.uniform(0, 2 * np.pi)
    # horizontal speed 0.5 h per second (slower when lower, as when approaching a landing spot):
    # ventral flow 0.5 rad/s, ~17 px between frames 0.1 s apart
    p1 = p0 + 0.05 * h * np.array([np.cos(ang), np.sin(ang), 0.0])
    Rb1 = Rb0 @ euler_to_R(*np.radians(rng.uniform(-0.5, 0.5, 3)))
    # telemetry: attitude from the gyro (exact here), displacement = EKF velocity × dt with 2 % error
    p1_odo = p0 + (p1 - p0) * (1.0 + rng.normal(0, 0.02)) + np.r_[rng.normal(0, 0.005, 2), 0.0]
    return dict(p0=p0, Rb0=Rb0, p1=p1, Rb1=Rb1, p1_odo=p1_odo, Rb1_odo=Rb1, dt=0.1, h=h)


def make_pairs(scenario_name: str, split: str, n: int, seed: int = 0):
    """Render ``n`` frame pairs of a scenario's ``split`` ("train" or "test"); returns (camera, plane, pairs)."""
    from ..camera import camera_pose
    from ..sim.render import Renderer
    from ..surfaces.features import north_in_image_deg
    from ..sim.scenario import load_scenario

    if split not in ("train", "test"):
        raise ValueError(f"split must be 'train' or 'test', got {split!r}")
    sc = load_scenario(scenario_name)
    rng = np.random.default_rng([seed, 0 if split == "train" else 1, sum(map(ord, scenario_name))])
    if scenario_name == "corridor":
        camera = forward_camera()
    else:
        camera = CameraModel.default()
    ren = Renderer(sc, camera, rng=rng)
    # heading errors from their own stream, so that poses and sensor noise are those of before
    rng_head = np.random.default_rng([seed, 0 if split == "train" else 1, sum(map(ord, scenario_name)), 3])
    pairs = []
    for k in range(n):
        for attempt in range(50):
            pose = _draw_pose(scenario_name, split, k, rng, n)
            R0, c0 = camera_pose(pose["p0"], pose["Rb0"], camera)
            r0 = ren.render(R0, c0)
            # a multicopter at height h does not fly over an obstacle taller than 0.6 h (nor does
            # the landing planner need to classify one from that close)
            if pose["h"] is None or not (np.nanmax(r0.height_above_ground_m) > 0.6 * pose["h"]):
                break
        R1, c1 = camera_pose(pose["p1"], pose["Rb1"], camera)
        R1o, c1o = camera_pose(pose["p1_odo"], pose["Rb1_odo"], camera)
        r1 = ren.render(R1, c1)
        north = None
        if pose["h"] is not None:  # downward camera
            north = north_in_image_deg(R0) + rng_head.normal(0.0, HEADING_ERROR_DEG)
        pairs.append(FramePair(r0.image, r1.image, r0.gray, r1.gray, r0.obstacle_id == -1, _true_flow(r0, camera, R1, c1),
                               R0, c0, R1, c1, R1o, c1o, k * 1.0, k * 1.0 + pose["dt"], north))
    return camera, sc.ground_plane, pairs


def motion_for_pair(pair: FramePair, camera: CameraModel, plane, labels: np.ndarray, n_regions: int, source: str,
                    cue_kw: dict | None = None, rng=0):
    """The motion cue of a pair: ``source`` "odometry" (ground homography) or "flowfit" (planar fit).

    ``rng``: seed (int or sequence) or ``numpy.random.Generator`` of the planar fit's RANSAC, so that
    a pair's cue is reproducible; the evaluation gives every pair its own seed.
    Returns ``(MotionCue, FOECheck)``; the cue is invalid (with the reason) when the FOE check fails.
    """
    from ..surfaces.motion import (MotionCue, foe_check, homography_from_poses, homography_map, motion_cue,
                                   plane_in_camera, planar_fit_map, relative_pose, rotation_map, track_corners,
                                   ventral_flow_check)

    cue_kw = cue_kw or {}
    H, W = pair.gray0.shape
    R01_odo, c01_odo = relative_pose(pair.R_ned_cam0, pair.c_ned0, pair.R_ned_cam1_odo, pair.c_ned1_odo)
    if source == "odometry":
        p0, p1 = track_corners(pair.gray0, pair.gray1)
        foe = foe_check(p0, p1, camera, c01_odo, R_c0_c1=R01_odo)
        if not foe.valid:
            return MotionCue.invalid(n_regions, (H, W), foe.reason), foe
        Hm = homography_from_poses(camera, pair.R_ned_cam0, pair.c_ned0, pair.R_ned_cam1_odo, pair.c_ned1_odo, plane)
        mx, my = homography_map(Hm, W, H)
    elif source == "flowfit":
        from ..flow.derotate import derotate
        from ..flow.planar_fit import fit_planar_flow
        from ..flow.track import CornerTracker

        tracker = CornerTracker()
        tracker.update(pair.gray0, pair.t0_s)
        tracks = tracker.update(pair.gray1, pair.t1_s)
        R_b0_b1 = camera.R_body_cam @ R01_odo @ camera.R_body_cam.T  # the gyro's integral (ideal)
        der = derotate(tracks, R_b0_b1, camera)
        if not der.valid:
            return MotionCue.invalid(n_regions, (H, W), f"derotate: {der.reason}"), None
        foe = foe_check(der.points0_px, der.points1_px, camera, c01_odo)
        if not foe.valid:
            return MotionCue.invalid(n_regions, (H, W), foe.reason), foe
        fit = fit_planar_flow(der.points0_px, der.flow_px, camera, der.dt_s, model="linear", rng=rng)
        if not fit.valid:
            return MotionCue.invalid(n_regions, (H, W), f"planar fit: {fit.reason}"), foe
        _, h_m = plane_in_camera(plane, pair.R_ned_cam0, pair.c_ned0)  # the rangefinder's job
        ok, why = ventral_flow_check(fit, c01_odo, h_m)
        if not ok:
            return MotionCue.invalid(n_regions, (H, W), why), foe
        mx, my = planar_fit_map(fit, camera, R01_odo)
    else:
        raise ValueError(f"source must be 'odometry' or 'flowfit', got {source!r}")
    rx, ry = rotation_map(camera, R01_odo)
    fg = np.hypot(mx - rx, my - ry)
    return motion_cue(pair.gray0, pair.gray1, mx, my, labels, n_regions, ground_flow_px=fg, **cue_kw), foe


#: smaller grids for --quick (structure tests): the same code paths, fewer candidates
QUICK_GRID = dict(seg_scales=(70.0,), radii=(1.0,), caps=(64,), weightings=("area",), betas=(0.25, 1.0), edge_cs=(0.0, 0.1),
                  biases=(0.0, 0.5), kappas_obstacle=(0.0, 4.0), kappas_ground=(0.0,))
FULL_GRID = dict(seg_scales=(70.0, 40.0), biases=(0.0, 0.125, 0.25, 0.5, 1.0), radii=(1.0, 2.0), caps=(64,), weightings=("area", "paper"), betas=(0.0625, 0.125, 0.25, 0.5, 1.0, 2.0, 4.0),
                 edge_cs=(0.0, 0.025, 0.05, 0.1, 0.2, 0.4), kappas_obstacle=(0.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0),
                 kappas_ground=(0.0, 1.0, 2.0, 4.0))


def evaluate(scenario_name: str, n_train: int = 25, n_test: int = 25, seed: int = 0, n_labelled_ssl: int = 2,
             grid: dict | None = None, n_folds: int = 3, n_anneal: int = 8, schedules=None,
             features: SurfaceParams | None = None) -> dict:
    """Run every method on one scenario; returns the JSON-able result dict.

    Parameters are chosen on the training images only (:func:`mav_ssl.surfaces.selection.select_parameters`,
    ``n_folds``-fold cross-validation over ``grid``; the Gibbs schedule on ``n_anneal`` training
    images); test images are used for nothing but the figures. ``features``: a SurfaceParams whose
    feature options (colour σ, texture contrast) every method uses (default SurfaceParams()).
    """
    from ..surfaces.gaussians import GaussianSet
    from ..surfaces.mrf import energy, gibbs_anneal
    from ..surfaces.pipeline import SurfaceClassifier, SurfaceParams, fit_world_model, labelled_gaussians
    from ..surfaces.selection import SCHEDULES, best_within_tie, image_counts, select_annealing, select_parameters, summarise
    from ..surfaces.world_model import WorldModel

    grid = dict(FULL_GRID if grid is None else grid)
    defaults = features or SurfaceParams()   # the feature options; the MRF's parameters are chosen below
    t = {}
    t0 = time.perf_counter()
    camera, plane, train = make_pairs(scenario_name, "train", n_train, seed)
    _, _, test = make_pairs(scenario_name, "test", n_test, seed)
    t["render"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    source = "odometry" if scenario_name == "corridor" else "flowfit"
    masks_train = [p.ground0 for p in train]
    seg_scales = tuple(grid.pop("seg_scales", (defaults.seg_scale,)))
    t["describe_and_motion"] = 0.0
    t["selection"] = 0.0

    # -- parameters, on the training images only ---------------------------------------------
    # the segmentation's k too: each candidate describes the training images and runs the whole
    # selection; the one whose MRF has the best CV J is kept (ties: the first listed)
    cands = {}
    for k_seg in seg_scales:
        t1 = time.perf_counter()
        p_seg = replace(defaults, seg_scale=float(k_seg))
        clf0 = SurfaceClassifier(WorldModel(), p_seg)
        fr_k = [clf0.describe(p.image0, p.north_deg0) for p in train]
        # one RANSAC seed per pair (the same for every segmentation: the fit does not depend on it)
        cues_k = [motion_for_pair(p, camera, plane, f.superpixels.labels, f.superpixels.n, source, rng=(seed, 0, i))
                  for i, (p, f) in enumerate(zip(train, fr_k))]
        t["describe_and_motion"] += time.perf_counter() - t1
        t1 = time.perf_counter()
        lab_k = [labelled_gaussians(f, m) for f, m in zip(fr_k, masks_train)]
        sel_k = select_parameters(fr_k, masks_train, [c for c, _ in cues_k], labelled=lab_k, n_folds=n_folds, params=p_seg, **grid)
        t["selection"] += time.perf_counter() - t1
        cands[float(k_seg)] = (sel_k, fr_k, cues_k, lab_k)
    seg_cv = {k: c[0].cv_J["mrf"] for k, c in cands.items()}
    k_best = best_within_tie(seg_cv)
    sel, fr_train, cues_train, labelled = cands[k_best]
    t1 = time.perf_counter()
    clf0 = SurfaceClassifier(WorldModel(), sel.mrf_params)
    fr_test = [clf0.describe(p.image0, p.north_deg0) for p in test]
    cues_test = [motion_for_pair(p, camera, plane, f.superpixels.labels, f.superpixels.n, source, rng=(seed, 1, i))
                 for i, (p, f) in enumerate(zip(test, fr_test))]
    t["describe_and_motion"] += time.perf_counter() - t1
    t1 = time.perf_counter()
    G = GaussianSet.concat([g for g, _ in labelled])
    L = np.concatenate([lab for _, lab in labelled])
    wm = WorldModel(merge_radius=sel.radius, max_per_label=sel.max_per_label).fit(G, L)
    clf = SurfaceClassifier(wm, sel.mrf_params)
    k_a = max(1, min(n_anneal, len(fr_train)))
    probs_a, starts_a = [], []
    for f in fr_train[:k_a]:
        prob, lam, _ = clf.problem(f)
        probs_a.append(prob)
        starts_a.append(np.where(lam != 0, lam, -1))
    sched, anneal_table = select_annealing(probs_a, starts_a, schedules or SCHEDULES, rng=[seed, 7])
    params = replace(sel.mrf_params, gibbs_t_start=float(sched[0]), gibbs_t_end=float(sched[1]), gibbs_sweeps=int(sched[2]))
    clf = SurfaceClassifier(wm, params)  # the appearance MRF (mrf, mrf_gibbs)
    params_m = sel.params  # with the motion terms (and the β chosen with them)
    clf_m = SurfaceClassifier(wm, params_m, motion_model=sel.motion_model)
    t["selection"] += time.perf_counter() - t1

    # -- figures -----------------------------------------------------------------------------
    t1 = time.perf_counter()
    out = {
        "scenario": scenario_name, "seed": seed, "motion_source": source, "n_train": n_train, "n_test": n_test,
        "selection": {
            "world_model": {"merge_radius": sel.radius, "max_per_label": sel.max_per_label,
                            "n_gaussians": wm.n_gaussians, "cv_J": sel.cv_J["world_model"]},
            "segmentation": {"seg_scale": params.seg_scale, "cv_J_mrf": {f"{k:g}": v for k, v in seg_cv.items()},
                             "mean_regions_train": float(np.mean([f.superpixels.n for f in fr_train]))},
            "mrf": {"weighting": params.weighting, "beta": params.beta, "edge_c": params.edge_c,
                    "obstacle_bias": params.obstacle_bias, "cv_J": sel.cv_J["mrf"]},
            "mrf_motion": {"motion_weight": grid.get("motion_weight", "bayes"), "kappa_ground": params_m.kappa_ground, "kappa_obstacle": params_m.kappa_obstacle,
                           "kappa_motion": params_m.kappa_motion, "beta": params_m.beta,
                           "motion_log_ratio": None if sel.motion_model is None else np.round(sel.motion_model.log_ratio_, 3).tolist(),
                           "cv_J": sel.cv_J.get("mrf_motion")},
            "gibbs": {"t_start": params.gibbs_t_start, "t_end": params.gibbs_t_end, "sweeps": params.gibbs_sweeps,
                      "mean_relative_excess_on_training": anneal_table},
            "n_folds": n_folds,
            "cv_scores": sel.scores,
        },
        "methods": {},
    }
    e_cut, e_gibbs = [], []
    rng = np.random.default_rng([seed, 11])
    for split, frames, pairs, cues in (("train", fr_train, train, cues_train), ("test", fr_test, test, cues_test)):
        rows = {m: [] for m in ("world_model", "mrf", "mrf_gibbs", "mrf_motion")}
        for f, p, (cue, _) in zip(frames, pairs, cues):
            r_mrf = clf.classify(frame=f)
            r_gibbs = clf.classify(frame=f, solver="gibbs", rng=rng)
            e_cut.append(r_mrf.energy)
            e_gibbs.append(r_gibbs.energy)
            rows["world_model"].append(image_counts(clf.classify(frame=f, mrf=False).ground_mask, p.ground0))
            rows["mrf"].append(image_counts(r_mrf.ground_mask, p.ground0))
            rows["mrf_gibbs"].append(image_counts(r_gibbs.ground_mask, p.ground0))
            rows["mrf_motion"].append(image_counts(clf_m.classify(frame=f, motion=cue).ground_mask, p.ground0))
        for m, c in rows.items():
            out["methods"].setdefault(m, {})[split] = summarise(c)
    t["classify"] = time.perf_counter() - t1

    # self-supervised: k labelled images, then the motion cue teaches the model on the training
    # pairs. It gets the library's default MRF parameters: the ones chosen above used all the
    # training labels, which this method is not supposed to have.
    t1 = time.perf_counter()
    k = int(n_labelled_ssl)
    wm_s = WorldModel()
    if k > 0:  # R chosen by CV on the k labelled images alone (folds of one image)
        wm_s, _ = fit_world_model(fr_train[:k], masks_train[:k], radii=grid.get("radii", (1.0, 2.0)), params=defaults)
    clf_s = SurfaceClassifier(wm_s, defaults)
    added = 0
    for f, (cue, _) in zip(fr_train, cues_train):
        added += clf_s.self_supervise(clf_s.classify(frame=f, motion=cue), cue)
    ss = {}
    for split, frames, pairs, cues in (("train", fr_train, train, cues_train), ("test", fr_test, test, cues_test)):
        ss[split] = summarise([image_counts(clf_s.classify(frame=f, motion=c).ground_mask, p.ground0)
                               for f, p, (c, _) in zip(frames, pairs, cues)])
        ss[split + "_no_motion"] = summarise([image_counts(clf_s.classify(frame=f).ground_mask, p.ground0)
                                              for f, p in zip(frames, pairs)])
    ss.update(n_labelled=k, regions_taught=added, n_gaussians=wm_s.n_gaussians)
    out["methods"]["self_supervised"] = ss
    t["self_supervised"] = time.perf_counter() - t1

    gap = np.asarray(e_cut) - np.asarray(e_gibbs)
    tol = 1e-9 * (1.0 + np.abs(np.asarray(e_gibbs)))
    out["graphcut_vs_gibbs"] = {
        "n": int(gap.size),
        "graphcut_above_gibbs": int(np.sum(gap > tol)),
        "max_graphcut_minus_gibbs": float(gap.max()) if gap.size else 0.0,
        "mean_gibbs_minus_graphcut": float(-gap.mean()) if gap.size else 0.0,
        "energy_graphcut": [float(x) for x in e_cut],
        "energy_gibbs": [float(x) for x in e_gibbs],
    }
    allc = cues_train + cues_test
    out["motion_cue"] = {
        "pairs": len(allc),
        "accepted": int(sum(1 for c, _ in allc if c.valid)),
        "rejected_reasons": sorted({c.reason for c, _ in allc if not c.valid}),
    }
    if scenario_name == "corridor":
        bumped = [i for i in range(n_train) if i % 8 == 7] + [n_train + i for i in range(n_test) if i % 8 == 7]
        out["motion_cue"]["bumps"] = len(bumped)
        out["motion_cue"]["bumps_rejected"] = int(sum(1 for i in bumped if not allc[i][0].valid))
        out["motion_cue"]["clean_rejected"] = int(sum(1 for i in range(len(allc)) if i not in bumped and not allc[i][0].valid))
    m = out["methods"]
    J = {k: m[k]["test"]["J"] for k in ("world_model", "mrf", "mrf_motion", "self_supervised")}
    out["acceptance"] = {
        "youden_J_test": J,
        "mrf_test_tpr>=0.95_and_fpr<=0.05": bool(m["mrf"]["test"]["tpr"] >= 0.95 and m["mrf"]["test"]["fpr"] <= 0.05),
        "mrf_beats_world_model(J)": bool(J["mrf"] > J["world_model"]),
        "mrf_motion_beats_mrf(J)": bool(J["mrf_motion"] > J["mrf"]),
        "graphcut_never_above_gibbs": out["graphcut_vs_gibbs"]["graphcut_above_gibbs"] == 0,
    }
    t["total"] = time.perf_counter() - t0
    out["time_s"] = t
    return out


def measure_fps(pairs, camera, plane, clf, source: str, n: int = 10) -> dict:
    """Frame rate of the classifier (describe + world model + graph cut) on one thread, and with the
    motion cue (tracking, FOE check, expected motion, similarity) included.

    OpenCV and BLAS are limited to one thread. ``fps`` is wall-clock (time.perf_counter): it
    includes whatever the other processes on the machine take from this one. ``fps_thread_cpu``
    is from the thread's CPU time (time.thread_time), what the frame costs on an idle core.
    """
    from threadpoolctl import threadpool_limits

    cv2.setNumThreads(1)
    sel = pairs[: max(1, min(n, len(pairs)))]
    with threadpool_limits(1):
        clf.classify(sel[0].image0, north_deg=sel[0].north_deg0)  # warm-up (first-call allocations, imports)
        c0, w0 = time.thread_time(), time.perf_counter()
        for p in sel:
            clf.classify(p.image0, north_deg=p.north_deg0)
        cpu, wall = (time.thread_time() - c0) / len(sel), (time.perf_counter() - w0) / len(sel)
        c0, w0 = time.thread_time(), time.perf_counter()
        rng = np.random.default_rng(0)
        for p in sel:
            f = clf.describe(p.image0, p.north_deg0)
            cue, _ = motion_for_pair(p, camera, plane, f.superpixels.labels, f.superpixels.n, source, rng=rng)
            clf.classify(frame=f, motion=cue)
        cpu_m, wall_m = (time.thread_time() - c0) / len(sel), (time.perf_counter() - w0) / len(sel)
    return {"fps": 1.0 / wall, "fps_thread_cpu": 1.0 / cpu, "fps_with_motion": 1.0 / wall_m,
            "fps_with_motion_thread_cpu": 1.0 / cpu_m, "ms_per_frame": 1e3 * wall, "ms_per_frame_thread_cpu": 1e3 * cpu,
            "ms_per_frame_with_motion": 1e3 * wall_m, "ms_per_frame_with_motion_thread_cpu": 1e3 * cpu_m,
            "frames": len(sel), "size": [camera.width_px, camera.height_px]}


def add_arguments(parser) -> None:
    """Options of ``mav-ssl eval surfaces``."""
    parser.add_argument("--scenario", choices=SCENARIOS, action="append", help="scenario(s) to run (default: both)")
    parser.add_argument("--seed", type=int, default=0, help="seed of poses, noise and the Gibbs sampler")
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="several seeds: every figure per seed, plus the spread of J and of the J differences")
    parser.add_argument("--n-train", type=int, default=25, help="training images per scenario (paper: 25)")
    parser.add_argument("--n-test", type=int, default=25, help="test images per scenario (paper: 25)")
    parser.add_argument("--quick", action="store_true", help="6 training + 6 test images and small grids, for tests")
    parser.add_argument("--colour-sigma-px", type=float, default=None, metavar="SIGMA",
                        help="sigma (px) of the local colour features, for comparison (default: the library's, 0: the pixel's own colour, as the paper)")
    parser.add_argument("--texture-contrast", action="store_true",
                        help="Gabor features as texture contrast (energy over the local luminance) instead of the raw energy, for comparison")


def _seed_summary(runs: dict) -> dict:
    """Spread over seeds of the test J per method and of the two differences the acceptance uses."""
    out = {}
    names = next(iter(runs.values()))["scenarios"].keys()
    for name in names:
        per = {s: r["scenarios"][name]["acceptance"]["youden_J_test"] for s, r in runs.items()}
        d1 = [j["mrf"] - j["world_model"] for j in per.values()]
        d2 = [j["mrf_motion"] - j["mrf"] for j in per.values()]
        tab = {"J_test": {str(s): j for s, j in per.items()}}
        for meth in ("world_model", "mrf", "mrf_motion", "self_supervised"):
            v = [j[meth] for j in per.values()]
            tab[meth] = {"mean": float(np.mean(v)), "min": float(np.min(v)), "max": float(np.max(v))}
        for key, d in (("mrf_minus_world_model", d1), ("mrf_motion_minus_mrf", d2)):
            tab[key] = {"mean": float(np.mean(d)), "min": float(np.min(d)), "max": float(np.max(d)),
                        "positive_in": f"{sum(x > 0 for x in d)}/{len(d)}"}
        # every acceptance check, as the number of seeds that pass it
        checks = [r["scenarios"][name]["acceptance"] for r in runs.values()]
        tab["acceptance_passed_in"] = {k: f"{sum(bool(c[k]) for c in checks)}/{len(checks)}" for k in checks[0] if k != "youden_J_test"}
        out[name] = tab
    return out


def run(args) -> dict:
    """Run the suite; returns the JSON object (progress goes to stderr)."""
    from threadpoolctl import threadpool_limits

    names = list(args.scenario or SCENARIOS)
    quick = getattr(args, "quick", False)
    n_train, n_test = (6, 6) if quick else (args.n_train, args.n_test)
    if n_train < 2 or n_test < 1:
        raise ValueError(f"need n_train >= 2 and n_test >= 1, got {n_train}, {n_test}")
    seeds = list(getattr(args, "seeds", None) or [args.seed])
    grid = QUICK_GRID if quick else FULL_GRID
    from ..surfaces.pipeline import SurfaceClassifier, SurfaceParams
    from ..surfaces.world_model import WorldModel

    # the feature options of the command line, for every scenario and the speed measurement
    features = SurfaceParams(texture_contrast=bool(getattr(args, "texture_contrast", False)))
    if getattr(args, "colour_sigma_px", None) is not None:
        features = replace(features, colour_sigma_px=float(args.colour_sigma_px))

    # one thread for OpenCV and BLAS throughout: the machine is shared, and multi-threaded BLAS on
    # small matrices only spins
    cv2.setNumThreads(1)
    result = {"suite": "surfaces", "seed": seeds[0], "n_train": n_train, "n_test": n_test, "quick": bool(quick),
              "texture_contrast": features.texture_contrast, "colour_sigma_px": features.colour_sigma_px,
              "grid": {k: list(v) for k, v in grid.items()}, "scenarios": {}}
    runs = {}
    with threadpool_limits(1):
        for seed in seeds:
            res = {}
            for name in names:
                _log(f"eval surfaces: {name}, seed {seed} ({n_train} train + {n_test} test pairs)")
                r = evaluate(name, n_train, n_test, seed, grid=grid, n_folds=2 if quick else 3, n_anneal=2 if quick else 8,
                             schedules=((1.0, 0.02, 30), (4.0, 0.02, 30)) if quick else None, features=features)
                res[name] = r
                for meth in ("world_model", "mrf", "mrf_motion", "self_supervised"):
                    te = r["methods"][meth]["test"]
                    _log(f"  {meth:16s} test TPR {te['tpr']:.4f} FPR {te['fpr']:.4f} J {te['J']:.4f}")
                _log(f"  ({r['time_s']['total']:.1f} s)")
            runs[seed] = {"scenarios": res}
        result["scenarios"] = runs[seeds[0]]["scenarios"]
        if len(seeds) > 1:
            result["seeds"] = seeds
            result["per_seed"] = {str(s): r["scenarios"] for s, r in runs.items() if s != seeds[0]}
            result["seed_summary"] = _seed_summary(runs)
            for name, tab in result["seed_summary"].items():
                _log(f"  {name}: mrf-world_model J {tab['mrf_minus_world_model']}, mrf_motion-mrf J {tab['mrf_motion_minus_mrf']}")
                _log(f"  {name}: acceptance checks passed in {tab['acceptance_passed_in']}")

        # speed on the landing field's frames (downward camera, the product's case), with the
        # classifier the evaluation chose for it
        name = names[0]
        sel = result["scenarios"][name]["selection"]

        n_fps = 3 if quick else 10
        camera, plane, pairs = make_pairs(name, "test", n_fps, seeds[0] + 1)
        cam_t, _, tr = make_pairs(name, "train", 4 if quick else 8, seeds[0])
        from ..surfaces.pipeline import fit_world_model

        params = replace(features, seg_scale=sel["segmentation"]["seg_scale"], weighting=sel["mrf"]["weighting"], beta=sel["mrf_motion"]["beta"],
                         edge_c=sel["mrf"]["edge_c"], obstacle_bias=sel["mrf"]["obstacle_bias"],
                         kappa_ground=sel["mrf_motion"]["kappa_ground"], kappa_obstacle=sel["mrf_motion"]["kappa_obstacle"],
                         kappa_motion=sel["mrf_motion"]["kappa_motion"])
        frs = [SurfaceClassifier(WorldModel(), params).describe(p.image0, p.north_deg0) for p in tr]
        wm, _ = fit_world_model(frs, [p.ground0 for p in tr], radii=(sel["world_model"]["merge_radius"],),
                                model_kw={"max_per_label": sel["world_model"]["max_per_label"]})
        source = "odometry" if name == "corridor" else "flowfit"
        from ..surfaces.motion_model import MotionLikelihood

        cues_t = [motion_for_pair(p, cam_t, plane, f.superpixels.labels, f.superpixels.n, source, rng=(seeds[0], 0, i))[0]
                  for i, (p, f) in enumerate(zip(tr, frs))]
        mm = MotionLikelihood().fit_frames(frs, [p.ground0 for p in tr], cues_t) if any(c.valid for c in cues_t) else None
        clf = SurfaceClassifier(wm, params, motion_model=mm)
        sp = measure_fps(pairs, camera, plane, clf, source, n=n_fps)
    sp["scenario"] = name
    sp["n_gaussians"] = wm.n_gaussians
    result["speed"] = sp
    result["fps"] = sp["fps"]
    _log(f"  fps {sp['fps']:.1f} wall-clock ({sp['fps_thread_cpu']:.1f} from thread CPU time); with the motion cue "
         f"{sp['fps_with_motion']:.1f} ({sp['fps_with_motion_thread_cpu']:.1f}); 320x240, one thread")
    return result
