"""Landing-map fusion (mav_ssl.landing.maps): properties of the conservative rule."""
import numpy as np
import pytest

from mav_ssl.landing.maps import footprint_safe, fuse_landing_maps, roughness_belief


def _grid(rng, shape=(30, 40)):
    return rng.uniform(0, 3, shape), rng.uniform(0, 1, shape), rng.uniform(0, 1.0, shape)


def test_bounds_and_monotonicity():
    rng = np.random.default_rng(0)
    r, p, h = _grid(rng)
    m = fuse_landing_maps(r, p, h)
    for a in (m.cost, m.obstacle_belief, m.uncertainty):
        assert a.shape == r.shape and np.all(a >= 0) and np.all(a <= 1)
    # rougher never cheaper; less ground probability never cheaper; more entropy never cheaper
    # when the appearance source says "safe" (it can only pull a belief toward 0.5)
    assert np.all(fuse_landing_maps(r + 0.3, p, h).cost >= m.cost - 1e-6)
    assert np.all(fuse_landing_maps(r, np.clip(p - 0.2, 0, 1), h).cost >= m.cost - 1e-6)
    smooth = np.full_like(r, 0.2)
    lo = fuse_landing_maps(smooth, None, np.full_like(r, 0.1))
    hi = fuse_landing_maps(smooth, None, np.full_like(r, 0.6))
    assert np.all(hi.cost >= lo.cost - 1e-6) and hi.cost.mean() > lo.cost.mean()


def test_conservative_either_confident_obstacle_makes_unsafe():
    rng = np.random.default_rng(1)
    r, p, _ = _grid(rng)
    rough = r.copy()
    rough[5:10, 5:10] = 5.0  # appearance: very rough, certain
    m = fuse_landing_maps(rough, np.ones_like(p), np.zeros_like(r))  # surfaces: certain ground
    assert not m.safe[5:10, 5:10].any()
    p2 = np.ones_like(p)
    p2[20:25, 20:25] = 0.0  # surfaces: certain obstacle
    m2 = fuse_landing_maps(np.zeros_like(r), p2, np.zeros_like(r))  # appearance: smooth, certain
    assert not m2.safe[20:25, 20:25].any()
    # both certain of ground: safe, cost near 0
    m3 = fuse_landing_maps(np.zeros_like(r), np.ones_like(p), np.zeros_like(r))
    assert m3.safe.all() and m3.cost.max() < 0.05


def test_uncertain_appearance_cannot_outvote_nor_certify():
    shape = (10, 10)
    # appearance says "rough" but with maximal entropy (an even posterior, in the appearance
    # module's own units): no information; surfaces certain ground → safe
    from mav_ssl.appearance.uncertainty import binary_entropy_bits

    h_max = binary_entropy_bits(0.5)
    m = fuse_landing_maps(np.full(shape, 5.0), np.ones(shape), np.full(shape, h_max))
    assert m.obstacle_belief.max() == pytest.approx(0.0, abs=1e-6) and m.safe.all()
    # alone, a clueless learner is "don't know" (0.5), which is not safe
    alone = fuse_landing_maps(np.zeros(shape), None, np.full(shape, h_max))
    assert alone.obstacle_belief == pytest.approx(0.5) and not alone.safe.any()
    # and the lost certainty shows in the cost: higher than with a confident smooth reading
    m_ok = fuse_landing_maps(np.zeros(shape), np.ones(shape), np.zeros(shape))
    assert np.all(m.cost > m_ok.cost)


def test_single_source_and_errors():
    rng = np.random.default_rng(2)
    r, p, h = _grid(rng)
    a = fuse_landing_maps(None, p)
    np.testing.assert_allclose(a.obstacle_belief, 1 - p, atol=1e-6)
    assert a.sources == ("surfaces",)
    b = fuse_landing_maps(r, None)
    np.testing.assert_allclose(b.obstacle_belief, roughness_belief(r, 1.0, 0.25), atol=1e-6)
    with pytest.raises(ValueError, match="needs"):
        fuse_landing_maps(None, None)
    with pytest.raises(ValueError, match="one size"):
        fuse_landing_maps(r, p[:-1])
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        fuse_landing_maps(None, p + 1.5)
    # the logistic is 0.5 at the threshold and symmetric about it
    assert roughness_belief(np.array([1.0]), 1.0, 0.3)[0] == pytest.approx(0.5)
    x = roughness_belief(np.array([0.7, 1.3]), 1.0, 0.3)
    assert x[0] + x[1] == pytest.approx(1.0, abs=1e-6)


def test_footprint_erodes_by_the_radius():
    safe = np.ones((41, 41), bool)
    safe[20, 20] = False
    fp = footprint_safe(safe, 3)
    yy, xx = np.mgrid[:41, :41]
    d = np.hypot(yy - 20, xx - 20)
    assert not fp[d <= 3].any()  # everything within the footprint of the bad pixel is out
    assert fp[(d > 4.5) & (yy >= 4) & (yy <= 36) & (xx >= 4) & (xx <= 36)].all()
    assert not fp[:3].any()  # image border counts unsafe
