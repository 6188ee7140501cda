"""Timing of the appearance stages for ``mav-ssl bench`` (the caller limits OpenCV/BLAS to one thread).

``stages_ms.textons`` — one frame's full appearance work while learning: the dictionary update
(Kohonen step on the frame's patches, timed on an unfrozen copy of the dictionary) plus
``AppearanceSSL.update`` in the regression phase (training patches → histogram → learner and Naive
Bayes ``partial_fit`` → central-window patches → histogram → ε̂ → posterior → entropy).
``stages_ms.map`` — the fast dense map of the whole frame, resampled to every pixel.
``baselines_ms.sliding_window_map`` — the paper's procedure on the same frames (50 × 50 px window,
4 px steps, 50 random patches per window, histogram, regression), vectorised over windows.
Medians over the frames; the labels used to fit the learners are synthetic (timing does not depend
on their values).
"""
from __future__ import annotations

import copy
import time

import numpy as np

from .appearance.dense_map import sliding_window_map
from .appearance.online import AppearanceSSL, default_dictionary
from .appearance.textons import TextonDictionary


class _Fit:
    """A trustworthy flow label (valid, enough motion) with a given ε*."""

    valid = True
    reason = ""
    mean_flow_px = 3.0
    n_inliers = 100
    roughness_rel = float("nan")

    def __init__(self, roughness_px: float):
        self.roughness_px = roughness_px


def _median_ms(fn, items) -> float:
    ts = []
    for it in items:
        t0 = time.perf_counter()
        fn(it)
        ts.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(ts))


def bench_appearance(frames, seed: int = 0, max_baseline_frames: int = 10) -> dict:
    """Median ms per frame of the appearance stages on ``frames`` (320×240 BGR, or gray).

    Colour frames use the default (YUV) dictionary, gray frames a gray one.  Returns
    ``{"stages_ms": {"textons", "map"}, "baselines_ms": {"sliding_window_map"}, "detail_ms": {...},
    "appearance": {...}}``.
    """
    frames = [np.asarray(f) for f in frames]
    if len(frames) < 4:
        raise ValueError(f"bench_appearance needs >= 4 frames, got {len(frames)}")
    color = frames[0].ndim == 3
    rng = np.random.default_rng(seed)
    D = default_dictionary(rng) if color else TextonDictionary(pyramid_level=1, rng=rng)
    S = AppearanceSSL(D, min_train=4, refit_every=10 ** 9)
    # learn until the dictionary freezes (cycling the frames), with synthetic labels
    for i in range(2000):
        S.update(frames[i % len(frames)], _Fit(float(rng.uniform(0.05, 1.0))))
        if D.frozen_ and S.fitted and S._nb_ready():
            break
    if not S.fitted:
        D.freeze()
        S.update(frames[0], _Fit(0.1))
    # timed passes ---------------------------------------------------------------------------------
    learning = copy.deepcopy(D)
    learning.unfreeze()
    patches = [learning.sample(f, window_px=S.train_window_px) for f in frames]
    dict_ms = _median_ms(learning.partial_fit_patches, patches)
    labels = rng.uniform(0.05, 1.0, len(frames))
    it = iter(labels)
    update_ms = _median_ms(lambda f: S.update(f, _Fit(float(next(it)))), frames)
    map_ms = _median_ms(lambda f: S.roughness_map(f).to_image(), frames)
    base = frames[:max_baseline_frames]
    base_ms = _median_ms(lambda f: sliding_window_map(D, S.regressor, f, 50, 4, 50, rng=rng), base)
    return {
        "stages_ms": {"textons": dict_ms + update_ms, "map": map_ms},
        "baselines_ms": {"sliding_window_map": base_ms},
        "detail_ms": {"dictionary_update": dict_ms, "update_learn_and_estimate": update_ms},
        "appearance": {"color": D.color, "pyramid_level": D.pyramid_level, "n_textons": D.n_textons,
                       "patch_px": D.patch_px, "n_patches": D.n_patches, "map_stride_px": S.map_stride_px,
                       "map_window_px": S.map_window_px, "baseline_frames": len(base)},
    }
