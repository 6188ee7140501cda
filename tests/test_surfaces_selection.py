"""Surfaces: the obstacle bias (field term, graph-cut monotonicity, chosen by CV on planted ambiguity)
and the motion cue at its Bayes weight."""
from types import SimpleNamespace

import numpy as np
import pytest

from mav_ssl.surfaces.gaussians import GaussianSet
from mav_ssl.surfaces.motion import MotionCue
from mav_ssl.surfaces.mrf import MRFProblem, solve_graphcut
from mav_ssl.surfaces.pipeline import SurfaceParams, describe, mrf_problem
from mav_ssl.surfaces.selection import select_parameters
from mav_ssl.surfaces.world_model import GROUND, OBSTACLE, Classification


def test_obstacle_bias_is_subtracted_per_mean_sized_region():
    rng = np.random.default_rng(3)
    fr = describe(rng.integers(0, 255, (60, 80, 3), dtype=np.uint8))
    n = fr.superpixels.n
    cls = Classification(label=rng.choice([-1, 1], n).astype(np.int8), confidence=rng.uniform(0, 3, n),
                         d_ground=np.zeros(n), d_obstacle=np.zeros(n))
    for wt, scale in (("paper", np.ones(n)), ("area", fr.counts / fr.counts.mean())):
        h0 = mrf_problem(fr, cls, SurfaceParams(weighting=wt)).field
        h1 = mrf_problem(fr, cls, SurfaceParams(weighting=wt, obstacle_bias=0.7)).field
        np.testing.assert_allclose(h0 - h1, 0.7 * scale, rtol=1e-12, atol=1e-12)


def test_graph_cut_ground_set_shrinks_as_the_obstacle_bias_grows():
    """Parametric min cut: lowering every node's field can only move nodes from ground to obstacle
    (the minimisers are nested), so a bias trades ground for safety monotonically."""
    rng = np.random.default_rng(4)
    for _ in range(20):
        n = 60
        e = np.array([(i, j) for i in range(n) for j in range(i + 1, n) if rng.random() < 0.08])
        w = rng.exponential(0.5, len(e))
        h = rng.normal(0, 1.5, n)
        prev = np.ones(n, bool)
        for b in np.linspace(-3, 3, 13):
            ground = solve_graphcut(MRFProblem(h - b, e, w)) == GROUND
            assert not np.any(ground & ~prev)
            prev = ground
        # at the minimum a ground node's local field is >= 0: h_i - b + sum_j w_ij >= 0 at b = 3
        support = np.bincount(e.ravel(), weights=np.r_[w, w], minlength=n)
        assert np.all(h[prev] - 3.0 + support[prev] >= 0)


def _planted(n_img=9, seed=0):
    """Images of 10 one-pixel regions in a chain (1-D feature): 6 ground (|x| <= 0.5), 2 clear
    obstacles (x = 3) and 2 obstacles that look almost like ground (x = 1.4: nearest Gaussian says
    ground with margin π = 0.2, while every ground region has π >= 2). The ambiguous obstacles
    are textured and move unlike the ground (o = 0.6); the rest is consistent (ζ' = 0.5, o = 0)."""
    rng = np.random.default_rng(seed)
    frames, masks, labelled, cues = [], [], [], []
    for _ in range(n_img):
        x = np.r_[rng.uniform(-0.5, 0.5, 6), 3.0, 3.0, 1.4, 1.4]
        order = rng.permutation(10)
        x = x[order]
        truth = (order < 6)
        labels = np.arange(10, dtype=np.int32).reshape(1, 10)
        n = 10
        edges = np.c_[np.arange(9), np.arange(1, 10)].astype(np.int32)
        graph = SimpleNamespace(edges=edges, boundary_count=np.ones(9, np.int64))
        sp = SimpleNamespace(labels=labels, n=n, sizes=np.ones(n, np.int64))
        frames.append(SimpleNamespace(superpixels=sp, graph=graph, counts=np.ones(n, np.int64), means=x[:, None],
                                      edge_strength=np.zeros(9)))
        masks.append(truth[None, :])
        labelled.append((GaussianSet(np.full(2, 500.0), np.array([[0.0], [3.0]]), np.ones((2, 1, 1))),
                         np.array([GROUND, OBSTACLE], np.int8)))
        ambiguous = (order >= 8)
        agree = np.where(ambiguous, 0.0, 0.5)
        o = np.where(ambiguous, 0.6, 0.0)
        cues.append(MotionCue(agree, agree, o, agree - o, np.zeros((1, 10), np.float32), True))
    return frames, masks, labelled, cues


def test_selection_chooses_the_bias_that_removes_planted_ambiguity():
    frames, masks, labelled, _ = _planted()
    # no coupling to speak of: the bias alone must do it
    sel = select_parameters(frames, masks, radii=(1.0,), betas=(1e-3,), edge_cs=(0.0,), biases=(0.0, 0.125, 0.25, 0.5, 4.0),
                            labelled=labelled)
    # 0.25 is the smallest candidate above the ambiguous margin 0.2 (and far below the ground's 2)
    assert sel.mrf_params.obstacle_bias == 0.25
    assert sel.cv_J["mrf"] == pytest.approx(1.0)
    assert sel.scores["mrf"]["weighting=area,beta=0.001,c=0,bias=0"] == pytest.approx(1.0 - 0.5)  # 2 of 4 obstacles called ground
    assert sel.scores["mrf"]["weighting=area,beta=0.001,c=0,bias=4"] < 1.0  # a bias above 2 eats ground


def test_bayes_motion_weight_fixes_what_appearance_cannot_with_nothing_chosen():
    frames, masks, labelled, cues = _planted()
    sel = select_parameters(frames, masks, cues, radii=(1.0,), betas=(1e-3,), edge_cs=(0.0,), biases=(0.0,), labelled=labelled)
    p = sel.params
    assert (p.kappa_motion, p.kappa_ground, p.kappa_obstacle) == (1.0, 0.0, 0.0)
    assert (p.beta, p.edge_c, p.obstacle_bias) == (sel.mrf_params.beta, sel.mrf_params.edge_c, sel.mrf_params.obstacle_bias)
    assert sel.cv_J["mrf"] == pytest.approx(0.5)
    # the learnt ratio of the ambiguous obstacles' bin, add-1 counts over 30 bins: no ground region
    # of 54 there, all 18 ambiguous of 36 obstacles: log(1/84) - log(19/66) = -3.19; at half its
    # value it outweighs the appearance margin 0.2
    assert sel.motion_model.log_ratio([0.0], [0.6])[0] == pytest.approx(np.log(1 / 84) - np.log(19 / 66))
    assert sel.cv_J["mrf_motion"] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        select_parameters(frames, masks, cues, motion_weight="guess", labelled=labelled)
