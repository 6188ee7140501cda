"""`mav-ssl eval surfaces`: traversable-surface classification on two rendered scenarios.

For each scenario (``landing_field_surfaces``: downward MAV camera at 6–8 m; ``corridor``:
forward-looking camera 0.4 m above the floor of an indoor corridor) 25 training and 25 test images
are rendered, each with the next frame of the motion (for the motion cue) and the renderer's
ground truth (``obstacle_id == -1`` is ground). Reported per method, on training and test images,
as the paper's Table I: mean over images of the ground true-positive rate (ground pixels called
ground / ground pixels) and false-positive rate (non-ground pixels called ground / non-ground
pixels), plus the pooled pixel rates.

Methods: ``world_model`` (nearest Gaussian, no MRF), ``mrf`` (graph cut), ``mrf_motion`` (with the
ground-plane motion cue ζ), ``self_supervised`` (world model built from 2 labelled training images
and then taught by the confident motion cue on the 25 training frame pairs, no other labels;
classified with the motion cue). Also: graph cut vs the Gibbs sampler's energy on every image, the
FOE check's acceptance, and the classifier's frame rate at 320×240 on one thread.

Motion cue: landing field — CornerTracker → derotate (ideal gyro: the true attitude change) →
fit_planar_flow (linear), checked against telemetry's ventral flow (velocity with 2 % error,
height) so that a box top that won RANSAC is not taken for the ground → predicted ground motion;
corridor — wheel odometry (with 1 % scale
noise) → ground homography. In the corridor 3 of every 25 pairs have an unmodelled 1.5° pitch
bump between the frames that the odometry does not know; the FOE check is expected to reject them.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass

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


def make_pairs(scenario_name: str, split: str, n: int, seed: int = 0):
    """Render ``n`` frame pairs of a scenario's ``split`` ("train" or "test"); returns (camera, plane, pairs)."""
    from ..camera import camera_pose
    from ..sim.render import Renderer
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
    pairs = []
    for k in range(n):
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
            dt = 0.1
        else:
            north = rng.uniform(-20.0, -3.0) if split == "train" else rng.uniform(3.0, 20.0)
            h = rng.uniform(6.0, 8.0)
            p0 = np.array([north, rng.uniform(-10.0, 10.0), -h])
            Rb0 = euler_to_R(np.radians(rng.uniform(-3, 3)), np.radians(rng.uniform(-3, 3)), np.radians(rng.uniform(0, 360)))
            ang = rng.uniform(0, 2 * np.pi)
            p1 = p0 + 0.35 * np.array([np.cos(ang), np.sin(ang), 0.0])
            Rb1 = Rb0 @ euler_to_R(*np.radians(rng.uniform(-0.5, 0.5, 3)))
            # telemetry: attitude from the gyro (exact here), displacement = EKF velocity × dt with 2 % error
            p1_odo = p0 + (p1 - p0) * (1.0 + rng.normal(0, 0.02)) + np.r_[rng.normal(0, 0.005, 2), 0.0]
            Rb1_odo = Rb1
            dt = 0.1
        R0, c0 = camera_pose(p0, Rb0, camera)
        R1, c1 = camera_pose(p1, Rb1, camera)
        R1o, c1o = camera_pose(p1_odo, Rb1_odo, camera)
        r0 = ren.render(R0, c0)
        r1 = ren.render(R1, c1)
        pairs.append(FramePair(r0.image, r1.image, r0.gray, r1.gray, r0.obstacle_id == -1, _true_flow(r0, camera, R1, c1),
                               R0, c0, R1, c1, R1o, c1o, k * 1.0, k * 1.0 + dt))
    return camera, sc.ground_plane, pairs


def motion_for_pair(pair: FramePair, camera: CameraModel, plane, labels: np.ndarray, n_regions: int, source: str,
                    cue_kw: dict | None = None):
    """The motion cue of a pair: ``source`` "odometry" (ground homography) or "flowfit" (planar fit).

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
        fit = fit_planar_flow(der.points0_px, der.flow_px, camera, der.dt_s, model="linear")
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


def _rates(pred: np.ndarray, truth: np.ndarray):
    tp = np.count_nonzero(pred & truth)
    fp = np.count_nonzero(pred & ~truth)
    P = np.count_nonzero(truth)
    N = truth.size - P
    return tp, fp, P, N


def _summary(counts):
    c = np.asarray(counts, dtype=np.float64)  # (k, 4): tp, fp, P, N
    tpr_i = c[:, 0] / np.maximum(c[:, 2], 1)
    fpr_i = np.where(c[:, 3] > 0, c[:, 1] / np.maximum(c[:, 3], 1), np.nan)
    return {
        "tpr": float(np.mean(tpr_i)),
        "fpr": float(np.nanmean(fpr_i)),
        "tpr_pooled": float(c[:, 0].sum() / max(c[:, 2].sum(), 1)),
        "fpr_pooled": float(c[:, 1].sum() / max(c[:, 3].sum(), 1)),
        "n_images": int(len(c)),
    }


def evaluate(scenario_name: str, n_train: int = 25, n_test: int = 25, seed: int = 0, n_labelled_ssl: int = 2,
             params=None, model_kw: dict | None = None, gibbs_sweeps: int = 60, radii=(1.0, 2.0)) -> dict:
    """Run every method on one scenario; returns the JSON-able result dict."""
    from ..surfaces.pipeline import SurfaceClassifier, SurfaceParams, fit_world_model
    from ..surfaces.mrf import gibbs_anneal
    from ..surfaces.world_model import WorldModel

    params = params or SurfaceParams()
    model_kw = model_kw or {}
    t_start = time.perf_counter()
    camera, plane, train = make_pairs(scenario_name, "train", n_train, seed)
    _, _, test = make_pairs(scenario_name, "test", n_test, seed)
    t_render = time.perf_counter() - t_start
    source = "odometry" if scenario_name == "corridor" else "flowfit"
    clf0 = SurfaceClassifier(WorldModel(**model_kw), params)
    fr_train = [clf0.describe(p.image0) for p in train]
    fr_test = [clf0.describe(p.image0) for p in test]
    cues_train = [motion_for_pair(p, camera, plane, f.superpixels.labels, f.superpixels.n, source) for p, f in zip(train, fr_train)]
    cues_test = [motion_for_pair(p, camera, plane, f.superpixels.labels, f.superpixels.n, source) for p, f in zip(test, fr_test)]

    wm, cv_scores = fit_world_model(fr_train, [p.ground0 for p in train], radii=radii, params=params, model_kw=model_kw)
    clf = SurfaceClassifier(wm, params)

    out = {"scenario": scenario_name, "motion_source": source, "n_gaussians": wm.n_gaussians,
           "n_ground_gaussians": int((wm.label_ == 1).sum()), "merge_radius": wm.merge_radius,
           "merge_radius_cv_J": {str(k): v for k, v in cv_scores.items()}, "methods": {}}
    energy_gap = []
    rng = np.random.default_rng(seed)
    for split, frames, pairs, cues in (("train", fr_train, train, cues_train), ("test", fr_test, test, cues_test)):
        rows = {m: [] for m in ("world_model", "mrf", "mrf_gibbs", "mrf_motion")}
        for f, p, (cue, _) in zip(frames, pairs, cues):
            r_wm = clf.classify(frame=f, mrf=False)
            r_mrf = clf.classify(frame=f)
            r_mm = clf.classify(frame=f, motion=cue)
            prob, lam, _ = clf.problem(f)
            y_g, e_g = gibbs_anneal(prob, np.where(lam != 0, lam, -1), rng=rng, n_sweeps=gibbs_sweeps)
            energy_gap.append(r_mrf.energy - e_g)
            rows["world_model"].append(_rates(r_wm.ground_mask, p.ground0))
            rows["mrf"].append(_rates(r_mrf.ground_mask, p.ground0))
            rows["mrf_gibbs"].append(_rates((y_g == 1)[f.superpixels.labels], p.ground0))
            rows["mrf_motion"].append(_rates(r_mm.ground_mask, p.ground0))
        for m, c in rows.items():
            out["methods"].setdefault(m, {})[split] = _summary(c)

    # self-supervised: 2 labelled images, then the motion cue teaches the model on the training pairs
    k = int(n_labelled_ssl)
    wm_s = WorldModel(**model_kw)
    if k > 0:  # R chosen by CV on the k labelled images alone (folds of one image)
        wm_s, _ = fit_world_model(fr_train[:k], [p.ground0 for p in train[:k]], radii=radii, params=params, model_kw=model_kw)
    clf_s = SurfaceClassifier(wm_s, params)
    added = 0
    for f, (cue, _) in zip(fr_train, cues_train):
        r = clf_s.classify(frame=f, motion=cue)
        added += clf_s.self_supervise(r, cue)
    ss = {}
    for split, frames, pairs, cues in (("train", fr_train, train, cues_train), ("test", fr_test, test, cues_test)):
        ss[split] = _summary([_rates(clf_s.classify(frame=f, motion=c).ground_mask, p.ground0) for f, p, (c, _) in zip(frames, pairs, cues)])
        ss[split + "_no_motion"] = _summary([_rates(clf_s.classify(frame=f).ground_mask, p.ground0) for f, p in zip(frames, pairs)])
    ss.update(n_labelled=k, regions_taught=added, n_gaussians=wm_s.n_gaussians if k or added else 0)
    out["methods"]["self_supervised"] = ss

    gap = np.asarray(energy_gap)
    out["graphcut_vs_gibbs"] = {
        "n": int(gap.size),
        "graphcut_above_gibbs": int(np.sum(gap > 1e-9 * (1.0 + np.abs(gap)))),
        "max_graphcut_minus_gibbs": float(gap.max()),
        "mean_gibbs_minus_graphcut": float(-gap.mean()),
    }
    foes = [c[1] for c in cues_train + cues_test]
    out["motion_cue"] = {
        "pairs": len(foes),
        "accepted": int(sum(1 for c, _ in cues_train + cues_test if c.valid)),
        "rejected_reasons": sorted({c.reason for c, _ in cues_train + cues_test if not c.valid}),
    }
    if scenario_name == "corridor":
        bumped = [i for i in range(n_train) if i % 8 == 7] + [n_train + i for i in range(n_test) if i % 8 == 7]
        allc = cues_train + cues_test
        out["motion_cue"]["bumps"] = len(bumped)
        out["motion_cue"]["bumps_rejected"] = int(sum(1 for i in bumped if not allc[i][0].valid))
        out["motion_cue"]["clean_rejected"] = int(sum(1 for i in range(len(allc)) if i not in bumped and not allc[i][0].valid))
    m = out["methods"]
    J = {k: m[k]["test"]["tpr"] - m[k]["test"]["fpr"] for k in ("world_model", "mrf", "mrf_motion", "self_supervised")}
    out["acceptance"] = {
        "youden_J_test": J,
        "mrf_test_tpr>=0.95_and_fpr<=0.05": bool(m["mrf"]["test"]["tpr"] >= 0.95 and m["mrf"]["test"]["fpr"] <= 0.05),
        "mrf_beats_world_model(J)": bool(J["mrf"] > J["world_model"]),
        "mrf_motion_beats_mrf(J)": bool(J["mrf_motion"] > J["mrf"]),
        "graphcut_never_above_gibbs": out["graphcut_vs_gibbs"]["graphcut_above_gibbs"] == 0,
    }
    out["time_s"] = {"render": t_render, "total": time.perf_counter() - t_start}
    return out


def measure_fps(pairs, camera, plane, clf, source: str, n: int = 10) -> dict:
    """Frame rate of the classifier (describe + world model + graph cut) on one thread, and with the
    motion cue (tracking, FOE check, expected motion, similarity) included.

    OpenCV and BLAS are limited to one thread; ``fps`` is from the process's CPU time, which does
    not count the time other processes on a shared machine take (``fps_wall`` does).
    """
    from threadpoolctl import threadpool_limits

    cv2.setNumThreads(1)
    sel = pairs[: max(1, min(n, len(pairs)))]
    with threadpool_limits(1):
        clf.classify(sel[0].image0)
        c0, w0 = time.process_time(), time.perf_counter()
        for p in sel:
            clf.classify(p.image0)
        cpu, wall = (time.process_time() - c0) / len(sel), (time.perf_counter() - w0) / len(sel)
        c0, w0 = time.process_time(), time.perf_counter()
        for p in sel:
            f = clf.describe(p.image0)
            cue, _ = motion_for_pair(p, camera, plane, f.superpixels.labels, f.superpixels.n, source)
            clf.classify(frame=f, motion=cue)
        cpu_m, wall_m = (time.process_time() - c0) / len(sel), (time.perf_counter() - w0) / len(sel)
    return {"fps": 1.0 / cpu, "fps_wall": 1.0 / wall, "fps_with_motion": 1.0 / cpu_m, "fps_with_motion_wall": 1.0 / wall_m,
            "ms_per_frame": 1e3 * cpu, "ms_per_frame_with_motion": 1e3 * cpu_m, "frames": len(sel),
            "size": [camera.width_px, camera.height_px]}


def add_arguments(parser) -> None:
    """Options of ``mav-ssl eval surfaces``."""
    parser.add_argument("--scenario", choices=SCENARIOS, action="append", help="scenario(s) to run (default: both)")
    parser.add_argument("--seed", type=int, default=0, help="seed of poses, noise and the Gibbs sampler")
    parser.add_argument("--n-train", type=int, default=25, help="training images per scenario (paper: 25)")
    parser.add_argument("--n-test", type=int, default=25, help="test images per scenario (paper: 25)")
    parser.add_argument("--quick", action="store_true", help="6 training + 6 test images, for tests")


def run(args) -> dict:
    """Run the suite; returns the JSON object (progress goes to stderr)."""
    names = list(args.scenario or SCENARIOS)
    n_train, n_test = (6, 6) if getattr(args, "quick", False) else (args.n_train, args.n_test)
    if n_train < 2 or n_test < 1:
        raise ValueError(f"need n_train >= 2 and n_test >= 1, got {n_train}, {n_test}")
    from ..surfaces.pipeline import SurfaceClassifier, SurfaceParams
    from ..surfaces.world_model import WorldModel

    result = {"suite": "surfaces", "seed": args.seed, "n_train": n_train, "n_test": n_test, "scenarios": {}}
    for name in names:
        _log(f"eval surfaces: {name} ({n_train} train + {n_test} test pairs)")
        r = evaluate(name, n_train, n_test, args.seed)
        result["scenarios"][name] = r
        m = r["methods"]
        for meth in ("world_model", "mrf", "mrf_motion", "self_supervised"):
            te = m[meth]["test"]
            _log(f"  {meth:16s} test TPR {te['tpr']:.4f} FPR {te['fpr']:.4f}")
    # speed on the landing field's frames (downward camera, the product's case)
    camera, plane, pairs = make_pairs(names[0], "test", 10, args.seed + 1)
    from ..surfaces.pipeline import fit_world_model

    frs = [SurfaceClassifier(WorldModel()).describe(p.image0) for p in pairs[:4]]
    clf = SurfaceClassifier(fit_world_model(frs, [p.ground0 for p in pairs[:4]], radii=(2.0,))[0], SurfaceParams())
    source = "odometry" if names[0] == "corridor" else "flowfit"
    sp = measure_fps(pairs, camera, plane, clf, source, n=10)
    sp["scenario"] = names[0]
    result["speed"] = sp
    result["fps"] = sp["fps"]
    _log(f"  fps {sp['fps']:.1f} (with motion cue {sp['fps_with_motion']:.1f}) at 320x240, one thread")
    return result
