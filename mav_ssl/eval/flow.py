"""``mav-ssl eval flow``: the flow pipeline on rendered flights, scored against the renderer's truth.

Four families of flights, all with multicopter-like rotations and a gyro sampled off the frame clock:

* lateral flights over flat ground and over an obstacle field, heights 2–10 m × speeds 0.3–3 m/s →
  ROC AUC of the roughness ε* for "obstacles cover > 5 % of the view" (``obstacle_auc``), pooled over
  the frames where the parallax is physically measurable, and per condition (all frames);
* descents → relative error of the divergence against the true 2·v_z/h;
* pure rotation over a static scene → RMS of the derotated flow (it should be zero);
* lateral flights over sloped ground → angle between the fitted and the true surface plane.

The pipeline never sees ground truth; only this scorer reads it.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..camera import CameraModel, camera_pose
from ..progress import info, progress
from .metrics import roc_auc

HEIGHTS_M = (2.0, 4.0, 6.0, 8.0, 10.0)
SPEEDS_M_S = (0.3, 1.0, 2.0, 3.0)
COVER_MIN = 0.05  # "obstacles cover > 5 % of the view"
MEASURABLE_HEIGHT_FRAC = 0.15  # obstacle at least 15 % of the flight height ...
MEASURABLE_FLOW_PX = 1.0  # ... and ground flow of at least 1 px/frame
CLEARANCE_FRAC = 0.7  # flights keep obstacles taller than 0.7·h out of view


@dataclass(frozen=True)
class FrameScore:
    """One frame pair: what the pipeline said and what the renderer knows."""

    valid: bool
    reason: str
    roughness_px: float
    roughness_rel: float
    divergence_1_s: float
    slope_rad: tuple
    n_corners: int
    derotated_flow_px: np.ndarray | None
    obstacle_cover: float
    tallest_obstacle_m: float
    height_m: float
    ground_flow_px: float
    true_divergence_1_s: float
    true_normal_cam: np.ndarray


def _true_translational_ground_flow(camera, plane, R0, c0, c1) -> float:
    """Median ground flow (px/frame) with rotation removed: ground points seen from frame 0 projected
    into a camera at frame 1's position with frame 0's orientation."""
    u, v = np.meshgrid(np.linspace(20, camera.width_px - 21, 9), np.linspace(20, camera.height_px - 21, 7))
    uv = np.stack([u.ravel(), v.ravel()], 1)
    pts, _ = camera.ground_intersection(uv, R0, c0, plane)
    ok = np.isfinite(pts[:, 0])
    if not ok.any():
        return 0.0
    uv1, _ = camera.project_ned(pts[ok], R0, c1)
    return float(np.median(np.linalg.norm(uv1 - uv[ok], axis=1)))


def run_flight(flight, renderer, camera: CameraModel, *, gyro_rad_s=None, model="linear", rng=None,
               keep_flow=False, derotation="exact") -> list[FrameScore]:
    """Render a flight, run track → derotate → fit on it, and score every frame pair."""
    from ..flow import (CornerTracker, derotate, derotate_small_angle, fit_planar_flow, integrate_rates,
                        rotation_prior_homography)

    rng = np.random.default_rng(rng)
    gyro = flight.gyro_rad_s if gyro_rad_s is None else gyro_rad_s
    scenario = renderer.scenario
    plane = scenario.ground_plane
    tracker = CornerTracker()
    truth_at = {}
    scores = []
    for i, t in enumerate(flight.t_s):
        R_ned_cam, c = camera_pose(flight.p_ned[i], flight.R_ned_body[i], camera)
        r = renderer.render(R_ned_cam, c)
        ids = r.obstacle_id
        visible = np.unique(ids[ids >= 0])
        tallest = max((scenario.obstacles[k].height_m for k in visible), default=0.0)
        height = float(-c[2] - plane.altitude_at(c[0], c[1]))
        truth_at[float(t)] = (i, R_ned_cam, c, float(np.mean(ids >= 0)), float(tallest), height)
        # the gyro between the two capture times: LK's starting point, then the derotation
        rot = integrate_rates(flight.imu_t_s, gyro, float(flight.t_s[i - 1]), float(t)) if i else None
        prior = rotation_prior_homography(rot, camera) if rot is not None else None
        tracks = tracker.update(r.gray, float(t), prior_homography=prior)
        if i == 0:
            continue
        i0, R0, c0, cover, tall, h0 = truth_at[float(tracks.t0_s)] if tracks.valid else truth_at[float(flight.t_s[i - 1])]
        dt = float(t - flight.t_s[i0])
        v_down = float((c[2] - c0[2]) / dt) if dt > 0 else 0.0
        h_mid = 0.5 * (h0 + height)
        true_div = 2.0 * v_down / h_mid if h_mid > 0 else float("nan")
        n_cam = R0.T @ plane.normal_ned
        n_cam = n_cam * np.sign(n_cam[2] or 1.0)
        gflow = _true_translational_ground_flow(camera, plane, R0, c0, c)
        common = dict(obstacle_cover=cover, tallest_obstacle_m=tall, height_m=h0, ground_flow_px=gflow,
                      true_divergence_1_s=true_div, true_normal_cam=n_cam)
        if not tracks.valid:
            scores.append(FrameScore(False, tracks.reason, np.nan, np.nan, np.nan, (np.nan, np.nan), 0, None, **common))
            continue
        if tracks.t0_s != flight.t_s[i - 1]:
            rot = integrate_rates(flight.imu_t_s, gyro, tracks.t0_s, tracks.t1_s)
        if derotation == "small_angle":
            flow = derotate_small_angle(tracks, rot, camera)
        else:
            flow = derotate(tracks, rot, camera)
        if not flow.valid:
            scores.append(FrameScore(False, flow.reason, np.nan, np.nan, np.nan, (np.nan, np.nan), 0, None, **common))
            continue
        fit = fit_planar_flow(flow.points0_px, flow.flow_px, camera, dt, model=model, rng=rng)
        scores.append(
            FrameScore(
                bool(fit.valid), fit.reason, float(fit.roughness_px), float(fit.roughness_rel),
                float(fit.divergence_1_s), tuple(np.asarray(fit.slope_rad, float)), int(fit.n_corners),
                np.asarray(flow.flow_px) if keep_flow else None, **common,
            )
        )
    return scores


def _obstacle_flights(scenario, camera, height, speed, n, duration_s, fps, rng, make_flight):
    """Flights whose track passes over a random obstacle mid-way, offset sideways by a random amount.

    A multicopter at height h does not fly into an obstacle as tall as itself: tracks that would bring
    an obstacle taller than ``CLEARANCE_FRAC``·h into the view are redrawn.
    """
    obstacles = list(scenario.obstacles)
    low = [o for o in obstacles if o.height_m <= CLEARANCE_FRAC * height]
    tall = [o for o in obstacles if o.height_m > CLEARANCE_FRAC * height]
    tall_ne = np.array([[o.north_m, o.east_m] for o in tall]).reshape(-1, 2)
    tall_r = np.array([_footprint_radius(o) for o in tall])
    half_diag = height * np.hypot(camera.width_px / 2, camera.height_px / 2) / camera.fx
    flights = []
    while len(flights) < n and low:
        ob = low[rng.integers(len(low))]
        heading = rng.uniform(0, 360)
        d = np.array([np.cos(np.radians(heading)), np.sin(np.radians(heading))])
        side = np.array([-d[1], d[0]]) * rng.uniform(-0.45, 0.45) * height
        start = np.array([ob.north_m, ob.east_m]) - d * speed * duration_s / 2 + side
        if len(tall):
            # distance of each tall obstacle from the flown segment
            s = np.clip((tall_ne - start) @ d, 0.0, speed * duration_s)
            dist = np.linalg.norm(tall_ne - (start + s[:, None] * d), axis=1)
            if np.any(dist < half_diag + tall_r + 0.5):
                continue
        flights.append(make_flight("lateral", height_m=height, speed_m_s=speed, heading_deg=heading,
                                   duration_s=duration_s, fps=fps, start_ne_m=tuple(start), rng=rng))
    return flights


def _footprint_radius(obstacle) -> float:
    if hasattr(obstacle, "radius_m"):
        return float(obstacle.radius_m)
    return 0.5 * float(np.hypot(*obstacle.size_m))


def _write_frames_csv(path, by_cond) -> None:
    import csv

    cols = ["height_bin_m", "speed_bin_m_s", "valid", "reason", "roughness_px", "roughness_rel", "n_corners",
            "obstacle_cover", "tallest_obstacle_m", "height_m", "ground_flow_px"]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for (h, v), scores in by_cond.items():
            for s in scores:
                w.writerow([h, v] + [getattr(s, c) for c in cols[2:]])


def add_arguments(parser) -> None:
    parser.add_argument("--seed", type=int, default=0, help="seed of flights, noise and RANSAC (default 0)")
    parser.add_argument("--model", choices=("linear", "quadratic"), default="linear",
                        help="planar flow model for the obstacle flights (default linear)")
    parser.add_argument("--frames", type=int, default=30, help="frames per flight (default 30, at 30 fps)")
    parser.add_argument("--flights-per-condition", type=int, default=3,
                        help="obstacle-field flights per height x speed bin (default 3), plus one over flat ground")
    parser.add_argument("--quick", action="store_true", help="a small subset (for smoke tests): fewer bins and frames")
    parser.add_argument("--plot", metavar="PNG",
                        help="also draw roughness against obstacle cover for the measurable frames to PNG")
    parser.add_argument("--frames-csv", metavar="PATH",
                        help="also write one row per obstacle-flight frame pair (pipeline output and truth) to PATH")


def run(args) -> dict:
    from ..sim.flight import add_gyro_noise, make_flight
    from ..sim.render import Renderer
    from ..sim.scenario import load_scenario

    t_start = time.monotonic()
    rng = np.random.default_rng(args.seed)
    camera = CameraModel.default()
    fps = 30.0
    n_frames = 12 if args.quick else args.frames
    heights = (2.0, 6.0, 10.0) if args.quick else HEIGHTS_M
    speeds = (0.3, 2.0) if args.quick else SPEEDS_M_S
    per_cond = 1 if args.quick else args.flights_per_condition
    duration = n_frames / fps

    flat = Renderer(load_scenario("flat_grass"), camera, rng=rng)
    field = Renderer(load_scenario("obstacle_field"), camera, rng=rng)
    sloped = Renderer(load_scenario("sloped_gravel"), camera, rng=rng)

    # --- obstacle detection ----------------------------------------------------------------------
    jobs = []
    for h in heights:
        for v in speeds:
            jobs.append((h, v, flat, make_flight("lateral", height_m=h, speed_m_s=v, heading_deg=rng.uniform(0, 360),
                                                 duration_s=duration, fps=fps, rng=rng)))
            for f in _obstacle_flights(field.scenario, camera, h, v, per_cond, duration, fps, rng, make_flight):
                jobs.append((h, v, field, f))
    by_cond: dict = {}
    for h, v, renderer, flight in progress(jobs, label="obstacle flights"):
        by_cond.setdefault((h, v), []).extend(run_flight(flight, renderer, camera, model=args.model, rng=rng))

    if getattr(args, "frames_csv", None):
        _write_frames_csv(args.frames_csv, by_cond)
    pooled_lab, pooled_eps, pooled_rel, pooled_cover = [], [], [], []
    n_invalid = 0
    cond_out = []
    for (h, v), scores in by_cond.items():
        ok = [s for s in scores if s.valid]
        n_invalid += len(scores) - len(ok)
        lab = [s.obstacle_cover > COVER_MIN for s in ok]
        eps = [s.roughness_px for s in ok]
        meas = [
            s.ground_flow_px >= MEASURABLE_FLOW_PX
            and (s.obstacle_cover <= COVER_MIN or s.tallest_obstacle_m >= MEASURABLE_HEIGHT_FRAC * s.height_m)
            for s in ok
        ]
        for s, m in zip(ok, meas):
            if m:
                pooled_lab.append(s.obstacle_cover > COVER_MIN)
                pooled_eps.append(s.roughness_px)
                pooled_rel.append(s.roughness_rel)
                pooled_cover.append((s.obstacle_cover, s.roughness_px))
        cond_out.append({
            "height_m": h, "speed_m_s": v, "auc": roc_auc(lab, eps), "frames": len(scores), "valid": len(ok),
            "positives": int(np.sum(lab)), "measurable": int(np.sum(meas)),
            "ground_flow_px_median": float(np.median([s.ground_flow_px for s in scores])),
            "roughness_px_median_clear": float(np.median([e for e, l in zip(eps, lab) if not l])) if not all(lab) else None,
            "roughness_px_median_obstacle": float(np.median([e for e, l in zip(eps, lab) if l])) if any(lab) else None,
        })

    if getattr(args, "plot", None):
        from .plot import scatter_png

        cover = np.array([c for c, _ in pooled_cover])
        eps = np.array([e for _, e in pooled_cover])
        scatter_png(args.plot, [("clear (cover <= 5 %)", cover[cover <= COVER_MIN], eps[cover <= COVER_MIN]),
                                ("obstacle (cover > 5 %)", cover[cover > COVER_MIN], eps[cover > COVER_MIN])],
                    xlabel="obstacle cover of the view (truth)", ylabel="roughness eps* (px/frame)",
                    title=f"eval flow: measurable frames, ROC AUC {roc_auc(pooled_lab, pooled_eps):.3f}", log_y=True)
        info(f"plot written to {args.plot}")

    # --- divergence on descents ------------------------------------------------------------------
    div_err = []
    descents = [(h, vz) for h in ((4.0, 8.0) if args.quick else (3.0, 5.0, 8.0, 10.0)) for vz in (0.5, 1.0, 1.5)]
    for h, vz in progress(descents, label="descents"):
        f = make_flight("descent", height_m=h, descent_m_s=vz, duration_s=duration, fps=fps, rng=rng)
        for s in run_flight(f, flat, camera, model="quadratic", rng=rng):
            if s.valid and np.isfinite(s.divergence_1_s) and s.true_divergence_1_s > 0:
                div_err.append(abs(s.divergence_1_s - s.true_divergence_1_s) / s.true_divergence_1_s)

    # --- derotation on pure rotation ---------------------------------------------------------------
    derot = {"exact": [], "exact_noisy_gyro": [], "small_angle": []}
    for k in progress(range(1 if args.quick else 3), label="rotations"):
        f = make_flight("hover_rotation", height_m=4.0 + 2 * k, duration_s=duration, fps=fps, rng=rng)
        noisy = add_gyro_noise(f, rng=rng)
        for key, gyro, mode in (("exact", f.gyro_rad_s, "exact"), ("exact_noisy_gyro", noisy.gyro_rad_s, "exact"),
                                ("small_angle", f.gyro_rad_s, "small_angle")):
            for s in run_flight(f, field, camera, gyro_rad_s=gyro, rng=rng, keep_flow=True, derotation=mode):
                if s.derotated_flow_px is not None:
                    derot[key].append(s.derotated_flow_px)

    def rms(chunks):
        if not chunks:
            return None
        a = np.concatenate(chunks)
        return float(np.sqrt(np.mean(np.sum(a**2, axis=1))))

    # --- slope -----------------------------------------------------------------------------------
    slope_err = []
    for h in progress((2.0, 6.0) if args.quick else (2.0, 4.0, 6.0), label="slopes"):
        for v in ((2.0,) if args.quick else (1.0, 2.0, 3.0)):
            f = make_flight("lateral", height_m=h, speed_m_s=v, heading_deg=rng.uniform(0, 360),
                            duration_s=duration, fps=fps, rng=rng, scenario_plane=sloped.scenario.ground_plane)
            for s in run_flight(f, sloped, camera, model=args.model, rng=rng):
                a, b = np.tan(s.slope_rad[0]), np.tan(s.slope_rad[1])
                if s.valid and np.isfinite(a) and np.isfinite(b):
                    n_est = np.array([-a, -b, 1.0]) / np.sqrt(a * a + b * b + 1)
                    slope_err.append(np.degrees(np.arccos(np.clip(abs(n_est @ s.true_normal_cam), 0, 1))))

    n_frames_total = sum(len(s) for s in by_cond.values())
    result = {
        "obstacle_auc": roc_auc(pooled_lab, pooled_eps),
        "obstacle_auc_speed_independent": roc_auc(pooled_lab, pooled_rel),
        "obstacle_auc_frames": len(pooled_lab),
        "obstacle_auc_positives": int(np.sum(pooled_lab)),
        "obstacle_auc_by_condition": cond_out,
        "divergence_rel_err_median": float(np.median(div_err)) if div_err else None,
        "divergence_frames": len(div_err),
        "derotation_residual_px_rms": rms(derot["exact"]),
        "derotation_residual_px_rms_noisy_gyro": rms(derot["exact_noisy_gyro"]),
        "derotation_residual_px_rms_small_angle": rms(derot["small_angle"]),
        "slope_err_deg_median": float(np.median(slope_err)) if slope_err else None,
        "slope_frames": len(slope_err),
        "frames": n_frames_total,
        "frames_invalid": n_invalid,
        "model": args.model,
        "seed": args.seed,
        "elapsed_s": time.monotonic() - t_start,
    }
    info(f"obstacle_auc={result['obstacle_auc']} divergence_rel_err_median={result['divergence_rel_err_median']} "
         f"derotation_residual_px_rms={result['derotation_residual_px_rms']} slope_err_deg_median={result['slope_err_deg_median']}")
    return result
