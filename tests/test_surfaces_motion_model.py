"""Learnt motion log-likelihood ratio: recovers planted bin probabilities; enters the field as κ L / 2."""
import numpy as np
import pytest
from scipy import stats

from mav_ssl.surfaces.motion_model import MotionLikelihood, region_truth


def test_log_ratio_recovers_planted_bin_probabilities(tmp_path):
    rng = np.random.default_rng(5)
    n = 200_000
    # ground: agreement ~ Beta(5, 2), no inconsistency; obstacles: both uniform on [0, 1)
    a_g, o_g = rng.beta(5, 2, n), rng.uniform(0, 0.02, n)
    a_o, o_o = rng.uniform(0, 1, n), rng.uniform(0, 1, n)
    m = MotionLikelihood(alpha=1.0, max_abs=5.0).fit(np.r_[a_g, a_o], np.r_[o_g, o_o], np.r_[np.ones(n, bool), np.zeros(n, bool)])
    ea, eo = np.asarray(m.agreement_edges), np.asarray(m.inconsistency_edges)
    for i in range(ea.size - 1):
        p_g = stats.beta(5, 2).cdf(ea[i + 1]) - stats.beta(5, 2).cdf(ea[i])
        for j in range(eo.size - 1):
            p_o = (ea[i + 1] - ea[i]) * (eo[j + 1] - eo[j])
            a_mid, o_mid = 0.5 * (ea[i] + ea[i + 1]), 0.5 * (eo[j] + eo[j + 1])
            got = m.log_ratio([a_mid], [o_mid])[0]
            if j == 0 and p_g * n > 2000:
                assert got == pytest.approx(np.log(p_g / p_o), abs=0.06), (i, j)
            elif j > 0:  # never seen on the ground: clipped obstacle evidence
                assert got == -5.0
    m2 = MotionLikelihood.load(_saved(m, tmp_path))
    np.testing.assert_array_equal(m2.log_ratio_, m.log_ratio_)


def _saved(m, tmp_path):
    path = tmp_path / "mm.npz"
    m.save(path)
    return path


def test_region_truth_majority_and_purity():
    labels = np.array([[0, 0, 1, 1], [0, 0, 1, 2]])
    gm = np.array([[1, 1, 1, 0], [1, 0, 0, 0]], bool)
    g, pure = region_truth(labels, gm, 3, min_purity=0.9)
    assert g.tolist() == [True, False, False]  # region 0: 3/4 ground, region 1: 1/3, region 2: 0
    assert pure.tolist() == [False, False, True]


def test_kappa_motion_adds_half_the_log_ratio_to_the_field():
    from mav_ssl.surfaces.motion import MotionCue
    from mav_ssl.surfaces.pipeline import SurfaceParams, describe, mrf_problem
    from mav_ssl.surfaces.world_model import Classification

    rng = np.random.default_rng(1)
    img = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
    fr = describe(img)
    n = fr.superpixels.n
    cls = Classification(label=rng.choice([-1, 1], n).astype(np.int8), confidence=rng.uniform(0, 3, n),
                         d_ground=np.zeros(n), d_obstacle=np.zeros(n))
    a, o = rng.uniform(0, 1, n), rng.uniform(0, 0.3, n)
    cue = MotionCue(a, a, o, a - o, np.zeros((60, 80), np.float32), True)
    mm = MotionLikelihood().fit(rng.uniform(0, 1, 500), rng.uniform(0, 0.3, 500), rng.random(500) < 0.5)
    for wt in ("paper", "area"):
        p0 = SurfaceParams(weighting=wt, kappa_ground=0.0, kappa_obstacle=0.0)
        h0 = mrf_problem(fr, cls, p0).field
        h1 = mrf_problem(fr, cls, SurfaceParams(weighting=wt, kappa_ground=0.0, kappa_obstacle=0.0, kappa_motion=3.0), cue, mm).field
        scale = fr.counts / fr.counts.mean() if wt == "area" else 1.0
        np.testing.assert_allclose(h1 - h0, 1.5 * mm.log_ratio(a, o) * scale, rtol=1e-12, atol=1e-12)
        # an invalid cue or no model: no motion term
        bad = MotionCue.invalid(n, (60, 80), "test")
        np.testing.assert_array_equal(mrf_problem(fr, cls, SurfaceParams(weighting=wt, kappa_ground=0.0, kappa_obstacle=0.0,
                                                                          kappa_motion=3.0), bad, mm).field, h0)
