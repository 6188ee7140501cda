"""``mav-ssl bench``: per-stage median time for one 320×240 frame, everything on one thread.

The standard sequence is a rendered lateral flight over the obstacle field. Every stage is timed on
the same frames in the same run, and baselines (the slow reference implementations) beside them, so
that a ratio between two numbers of one report is meaningful even on a loaded machine.
"""
from __future__ import annotations

import os
import time
from contextlib import contextmanager

import cv2
import numpy as np

from .progress import info, progress

STANDARD = dict(scenario="obstacle_field", height_m=4.0, speed_m_s=1.5, fps=30.0)


@contextmanager
def single_thread():
    """OpenCV and the BLAS behind numpy limited to one thread for the duration."""
    from threadpoolctl import threadpool_limits

    old = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(limits=1):
            yield
    finally:
        cv2.setNumThreads(old)


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def standard_sequence(n_frames: int = 60, seed: int = 0):
    """Rendered frames of the standard flight: ``(camera, flight, renders, render_ms)``."""
    from .camera import CameraModel
    from .sim.flight import make_flight
    from .sim.render import Renderer
    from .sim.scenario import load_scenario

    camera = CameraModel.default()
    scenario = load_scenario(STANDARD["scenario"])
    rng = np.random.default_rng(seed)
    flight = make_flight(
        "lateral",
        height_m=STANDARD["height_m"],
        speed_m_s=STANDARD["speed_m_s"],
        heading_deg=30.0,
        duration_s=n_frames / STANDARD["fps"],
        fps=STANDARD["fps"],
        start_ne_m=(-3.0, -2.0),
        rng=rng,
    )
    renderer = Renderer(scenario, camera, rng=rng)
    renders, render_ms = [], []
    for i in progress(range(len(flight.t_s)), label="render"):
        t0 = time.perf_counter()
        renders.append(renderer.render_pose(flight.p_ned[i], flight.R_ned_body[i]))
        render_ms.append(_ms(t0))
    return camera, flight, renders, render_ms


def bench_flow(camera, flight, grays) -> dict:
    """Median ms of track, derotate (gyro integration + homography) and fit; median corner count."""
    from .flow import CornerTracker, GyroBuffer, derotate, fit_planar_flow, rotation_prior_homography

    gyro = GyroBuffer()
    for t_imu, w in zip(flight.imu_t_s, flight.gyro_rad_s):
        gyro.add(float(t_imu), w)
    tracker = CornerTracker()
    track_ms, derot_ms, fit_ms, corners = [], [], [], []
    rng = np.random.default_rng(0)
    for i, gray in enumerate(grays):
        t = float(flight.t_s[i])
        # as the loop does it: the gyro rotation (derotate stage) seeds LK (track stage)
        t0 = time.perf_counter()
        rot = gyro.integrate(float(flight.t_s[i - 1]), t) if i else None
        prior = rotation_prior_homography(rot, camera) if rot is not None else None
        dt_gyro = _ms(t0)
        t0 = time.perf_counter()
        tracks = tracker.update(gray, t, prior_homography=prior)
        dt_track = _ms(t0)
        if not tracks.valid:
            continue
        t0 = time.perf_counter()
        flow = derotate(tracks, rot, camera)
        dt_derot = _ms(t0) + dt_gyro
        t0 = time.perf_counter()
        fit_planar_flow(flow.points0_px, flow.flow_px, camera, tracks.t1_s - tracks.t0_s, rng=rng)
        dt_fit = _ms(t0)
        track_ms.append(dt_track)
        derot_ms.append(dt_derot)
        fit_ms.append(dt_fit)
        corners.append(len(tracks.points0_px))
    if not track_ms:
        raise ValueError("no valid frame pair in the benchmark sequence: the tracker rejected every frame")
    return {
        "track": float(np.median(track_ms)),
        "derotate": float(np.median(derot_ms)),
        "fit": float(np.median(fit_ms)),
        "corners": int(np.median(corners)),
    }


def add_arguments(parser) -> None:
    parser.add_argument("--frames", type=int, default=60, help="frames in the standard sequence (default 60)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the rendered sequence (default 0)")
    parser.add_argument("--no-appearance", action="store_true", help="time the flow stages only")


def run(args) -> dict:
    if args.frames < 10:
        raise ValueError(f"--frames={args.frames} should be >= 10")
    with single_thread():
        camera, flight, renders, render_ms = standard_sequence(args.frames, args.seed)
        grays = [r.gray for r in renders]
        info("timing flow stages ...")
        flow = bench_flow(camera, flight, grays)
        stages = {
            "render": float(np.median(render_ms)),
            "track": flow["track"],
            "derotate": flow["derotate"],
            "fit": flow["fit"],
        }
        stages["flow_total"] = stages["track"] + stages["derotate"] + stages["fit"]
        baselines, ratios = {}, {}
        if not args.no_appearance:
            from .bench_appearance import bench_appearance

            info("timing appearance stages ...")
            app = bench_appearance([r.image for r in renders], seed=args.seed)
            stages.update(app["stages_ms"])
            baselines.update(app["baselines_ms"])
            if stages.get("map"):
                ratios["sliding_window_map_over_map"] = baselines["sliding_window_map"] / stages["map"]
    return {
        "frame": [camera.width_px, camera.height_px],
        "frames": len(grays),
        "corners": flow["corners"],
        "threads": {"opencv": 1, "blas": 1},
        "stages_ms": stages,
        "baselines_ms": baselines,
        "ratios": ratios,
        "sequence": dict(STANDARD, seed=args.seed, cpu_count=os.cpu_count()),
    }
