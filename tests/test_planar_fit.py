"""Planar flow fit: exact synthetic flow from the closed-form model, planted outliers, the four
Paparazzi bugs, degenerate and invalid input."""
import numpy as np
import pytest

from mav_ssl.camera import CameraModel
from mav_ssl.flow import fit_planar_flow

CAM = CameraModel.default()
DT = 1.0 / 30.0


def _uv(n, rng):
    return rng.uniform([5.0, 5.0], [CAM.width_px - 6.0, CAM.height_px - 6.0], size=(n, 2))


def _xy(uv):
    return (uv[:, 0] - CAM.cx) / CAM.fx, (uv[:, 1] - CAM.cy) / CAM.fy


def planar_flow_px(uv, V, h, a, b, dt=DT):
    """Paper eqs. (1)-(2), written from the physics: u = (-Vx + x Vz)/Z, 1/Z = (1 - a x - b y)/h."""
    x, y = _xy(uv)
    inv_z = (1.0 - a * x - b * y) / h
    u = (-V[0] + x * V[2]) * inv_z * dt
    v = (-V[1] + y * V[2]) * inv_z * dt
    return np.stack([u * CAM.fx, v * CAM.fy], axis=1)


def linear_flow_px(uv, pu, pv):
    x, y = _xy(uv)
    phi = np.stack([np.ones_like(x), x, y], 1)
    return np.stack([phi @ pu * CAM.fx, phi @ pv * CAM.fy], 1)


# --- exact planar flow ------------------------------------------------------------------------
def test_lateral_flight_over_slope_is_exactly_linear():
    # Vz = 0: the second-order terms vanish, the linear model is exact (paper, end of II-A).
    rng = np.random.default_rng(0)
    uv = _uv(120, rng)
    V, h, a, b = np.array([1.5, -0.8, 0.0]), 3.0, 0.3, -0.2
    fit = fit_planar_flow(uv, planar_flow_px(uv, V, h, a, b), CAM, DT, model="linear", rng=1)
    assert fit.valid and fit.reason == ""
    assert fit.roughness_px < 1e-10
    w = V / h * DT
    np.testing.assert_allclose(fit.params_u, [-w[0], w[0] * a, w[0] * b], atol=1e-12)
    np.testing.assert_allclose(fit.params_v, [-w[1], w[1] * a, w[1] * b], atol=1e-12)
    np.testing.assert_allclose(fit.ventral_flow_1_s, V[:2] / h, rtol=1e-9)
    np.testing.assert_allclose(fit.slope_rad, np.arctan([a, b]), atol=1e-9)
    assert fit.slope_observable
    assert abs(fit.divergence_1_s) < 1e-9
    # The paper's D = pu1 + pv2 is biased by slope under lateral motion: 2ωz + ωx a + ωy b.
    np.testing.assert_allclose(fit.divergence_paper_1_s, (V[0] * a + V[1] * b) / h, rtol=1e-9)
    assert fit.n_inliers == fit.n_corners == 120 and fit.inlier_mask.all()


def test_descent_over_level_ground_divergence_and_time_to_contact():
    rng = np.random.default_rng(2)
    uv = _uv(100, rng)
    V, h = np.array([0.5, 0.3, 0.8]), 4.0  # Vz > 0: moving down the optical axis, approaching
    fit = fit_planar_flow(uv, planar_flow_px(uv, V, h, 0.0, 0.0), CAM, DT, model="linear", rng=0)
    assert fit.valid and fit.roughness_px < 1e-10
    np.testing.assert_allclose(fit.divergence_1_s, 2 * V[2] / h, rtol=1e-9)
    np.testing.assert_allclose(fit.time_to_contact_s, h / V[2], rtol=1e-9)
    np.testing.assert_allclose(fit.slope_rad, [0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(fit.ventral_flow_1_s, V[:2] / h, rtol=1e-9)


def test_quadratic_model_is_exact_for_general_motion_over_a_slope():
    rng = np.random.default_rng(3)
    uv = _uv(150, rng)
    V, h, a, b = np.array([1.2, -0.5, 0.6]), 3.0, 0.25, -0.15
    fit = fit_planar_flow(uv, planar_flow_px(uv, V, h, a, b), CAM, DT, model="quadratic", rng=0)
    assert fit.valid and fit.roughness_px < 1e-10
    w = V / h * DT
    np.testing.assert_allclose(
        fit.params_u, [-w[0], w[0] * a + w[2], w[0] * b, -a * w[2], -b * w[2]], atol=1e-12)
    np.testing.assert_allclose(
        fit.params_v, [-w[1], w[1] * a, w[1] * b + w[2], -b * w[2], -a * w[2]], atol=1e-12)
    np.testing.assert_allclose(fit.divergence_1_s, 2 * V[2] / h, rtol=1e-9)
    np.testing.assert_allclose(fit.divergence_paper_1_s, (2 * V[2] + V[0] * a + V[1] * b) / h, rtol=1e-9)
    np.testing.assert_allclose(fit.slope_rad, np.arctan([a, b]), atol=1e-9)
    # The linear model on the same flow leaves the second-order terms as roughness.
    lin = fit_planar_flow(uv, planar_flow_px(uv, V, h, a, b), CAM, DT, model="linear", rng=0)
    assert lin.roughness_px > 1e-3


def test_pure_descent_slope_only_from_the_quadratic_terms():
    rng = np.random.default_rng(4)
    uv = _uv(150, rng)
    V, h, a, b = np.array([0.0, 0.0, 1.0]), 2.0, -0.3, 0.2
    flow = planar_flow_px(uv, V, h, a, b)
    quad = fit_planar_flow(uv, flow, CAM, DT, model="quadratic", rng=0)
    assert quad.valid and quad.slope_observable
    np.testing.assert_allclose(quad.slope_rad, np.arctan([a, b]), atol=1e-9)
    np.testing.assert_allclose(quad.divergence_1_s, 2 * V[2] / h, rtol=1e-9)
    lin = fit_planar_flow(uv, flow, CAM, DT, model="linear", rng=0)
    # No ventral flow: the linear coefficients carry no slope information.
    assert lin.valid and not lin.slope_observable
    assert np.all(np.isnan(lin.slope_rad)) and np.all(np.isinf(lin.slope_std_rad))


def test_hover_gives_zero_flow_quantities():
    rng = np.random.default_rng(5)
    uv = _uv(60, rng)
    fit = fit_planar_flow(uv, np.zeros((60, 2)), CAM, DT, rng=0)
    assert fit.valid and fit.roughness_px == 0.0 and fit.mean_flow_px == 0.0
    assert np.isnan(fit.roughness_rel)
    assert fit.divergence_1_s == 0.0 and fit.time_to_contact_s == np.inf
    assert not fit.slope_observable


def test_climbing_gives_negative_time_to_contact():
    rng = np.random.default_rng(6)
    uv = _uv(80, rng)
    V, h = np.array([0.0, 0.4, -0.5]), 5.0
    fit = fit_planar_flow(uv, planar_flow_px(uv, V, h, 0.0, 0.0), CAM, DT, rng=0)
    np.testing.assert_allclose(fit.time_to_contact_s, h / V[2], rtol=1e-9)
    assert fit.time_to_contact_s < 0


def test_roughness_rel_does_not_grow_with_speed():
    rng = np.random.default_rng(7)
    uv = _uv(100, rng)
    out = np.arange(0, 100, 5)
    fits = []
    for speed in (0.5, 2.0):
        flow = planar_flow_px(uv, np.array([speed, 0.3 * speed, 0.0]), 3.0, 0.1, 0.0)
        flow[out] *= 1.8  # an obstacle: closer, so proportionally faster
        fits.append(fit_planar_flow(uv, flow, CAM, DT, threshold_px=0.05, rng=0))
    np.testing.assert_allclose(fits[1].roughness_px, 4 * fits[0].roughness_px, rtol=1e-9)
    np.testing.assert_allclose(fits[1].roughness_rel, fits[0].roughness_rel, rtol=1e-9)


def test_obstacle_points_raise_roughness():
    rng = np.random.default_rng(8)
    uv = _uv(120, rng)
    V, h = np.array([1.0, 0.5, 0.0]), 3.0
    flat = fit_planar_flow(uv, planar_flow_px(uv, V, h, 0.0, 0.0), CAM, DT, rng=0)
    flow = planar_flow_px(uv, V, h, 0.0, 0.0)
    box = (uv[:, 0] > 200) & (uv[:, 1] < 100)  # a 1.5 m box top: depth 1.5 m instead of 3 m
    flow[box] = planar_flow_px(uv[box], V, h - 1.5, 0.0, 0.0)
    rough = fit_planar_flow(uv, flow, CAM, DT, rng=0)
    assert rough.roughness_px > 20 * max(flat.roughness_px, 1e-3)
    assert not rough.inlier_mask[box].any() and rough.inlier_mask[~box].all()


# --- planted outliers and the four Paparazzi bugs -----------------------------------------------
# Anisotropic truth: every coefficient different, so swapped slots (x<->y, u<->v) show.
PU = np.array([-0.011, 0.004, -0.0025])
PV = np.array([0.007, 0.0015, 0.006])


def _planted(rng, n=100, n_out=30, out_min_px=3.0, out_max_px=15.0):
    uv = _uv(n, rng)
    flow = linear_flow_px(uv, PU, PV)
    out = np.sort(rng.choice(n, n_out, replace=False))
    ang = rng.uniform(0, 2 * np.pi, n_out)
    mag = rng.uniform(out_min_px, out_max_px, n_out)
    offsets = np.zeros((n, 2))
    offsets[out] = np.stack([mag * np.cos(ang), mag * np.sin(ang)], 1)
    return uv, flow + offsets, out, offsets


def test_bug1_arguments_in_their_slots_exact_inlier_set_and_parameters():
    # Paparazzi passed the threshold as the iteration count and vice versa. With T = 0.5 px and
    # 50 iterations the exact inlier set must come out; swapped (T = 50 px, 0.5 iterations) it
    # could not (every outlier is within 15 px).
    rng = np.random.default_rng(10)
    uv, flow, out, _ = _planted(rng)
    fit = fit_planar_flow(uv, flow, CAM, DT, threshold_px=0.5, n_iterations=50, rng=11)
    expected = np.ones(100, bool)
    expected[out] = False
    np.testing.assert_array_equal(fit.inlier_mask, expected)
    assert fit.n_inliers == 70
    np.testing.assert_allclose(fit.params_u, PU, atol=1e-12)
    np.testing.assert_allclose(fit.params_v, PV, atol=1e-12)
    # The threshold is in px: a threshold above the outliers' size takes them in.
    loose = fit_planar_flow(uv, flow, CAM, DT, threshold_px=50.0, n_iterations=50, rng=11)
    assert loose.inlier_mask.all()


@pytest.mark.parametrize("seed", range(6))
def test_bug2_roughness_from_the_refit_parameters_not_the_last_sample(seed):
    # Inlier noise orthogonal to the design: least squares on the inliers returns the truth
    # exactly, while every minimal sample (3 noisy corners) gives slightly different parameters.
    # So ε* must equal the closed-form mean |residual| of the TRUE model over all corners.
    rng = np.random.default_rng(100 + seed)
    uv, flow, out, offsets = _planted(rng, n=90, n_out=20)
    inl = np.setdiff1d(np.arange(90), out)
    x, y = _xy(uv[inl])
    phi = np.stack([np.ones_like(x), x, y], 1)
    noise = rng.normal(size=(len(inl), 2))
    noise -= phi @ np.linalg.lstsq(phi, noise, rcond=None)[0]  # project out the design
    noise *= 0.2 / np.abs(noise).max()
    flow[inl] += noise
    fit = fit_planar_flow(uv, flow, CAM, DT, threshold_px=1.0, n_iterations=60, rng=seed)
    np.testing.assert_allclose(fit.params_u, PU, atol=1e-12)
    np.testing.assert_allclose(fit.params_v, PV, atol=1e-12)
    residual_true = flow - linear_flow_px(uv, PU, PV)
    expected = np.mean(np.abs(residual_true[:, 0])) + np.mean(np.abs(residual_true[:, 1]))
    np.testing.assert_allclose(fit.roughness_px, expected, rtol=1e-9)
    np.testing.assert_allclose(fit.residuals_px, residual_true, atol=1e-9)


def test_bug3_subpixel_residuals_are_not_truncated_by_integer_abs():
    # ±0.3 px residuals in u and v (a deterministic pattern orthogonal to [1, x, y], so the fit
    # is the truth): ε* = 0.3 + 0.3 = 0.6. An integer abs() would give 0.
    base = np.array([[40.0, 30.0], [90.0, 70.0], [120.0, 20.0], [25.0, 95.0], [140.0, 110.0]])
    q = []
    s = []
    for dx, dy in base:
        q += [(dx, dy), (-dx, -dy), (-dx, dy), (dx, -dy)]
        s += [1.0, 1.0, -1.0, -1.0]
    uv = np.array(q) + [CAM.cx, CAM.cy]
    s = np.array(s)
    flow = linear_flow_px(uv, PU, PV) + 0.3 * np.stack([s, -s], 1)
    fit = fit_planar_flow(uv, flow, CAM, DT, threshold_px=1.0, rng=0)
    assert fit.valid and fit.n_inliers == len(uv)
    np.testing.assert_allclose(fit.roughness_px, 0.6, rtol=1e-9)
    np.testing.assert_allclose(np.abs(fit.residuals_px), 0.3, rtol=1e-9)


def test_bug4_large_negative_residuals_are_not_inliers():
    # Paparazzi tested `residual < threshold` without abs: every large negative error passed.
    rng = np.random.default_rng(12)
    uv = _uv(80, rng)
    flow = linear_flow_px(uv, PU, PV)
    out = np.arange(3, 80, 4)  # 20 outliers
    flow[out, 0] -= 10.0
    flow[out[::2], 1] -= 7.0
    fit = fit_planar_flow(uv, flow, CAM, DT, threshold_px=1.0, rng=0)
    assert not fit.inlier_mask[out].any()
    assert fit.n_inliers == 60
    expected = (10.0 * 20 + 7.0 * 10) / 80
    np.testing.assert_allclose(fit.roughness_px, expected, rtol=1e-9)


def test_same_seed_same_result_and_seed_independent_answer():
    rng = np.random.default_rng(13)
    uv, flow, out, _ = _planted(rng)
    f1 = fit_planar_flow(uv, flow, CAM, DT, threshold_px=0.5, rng=5)
    f2 = fit_planar_flow(uv, flow, CAM, DT, threshold_px=0.5, rng=5)
    f3 = fit_planar_flow(uv, flow, CAM, DT, threshold_px=0.5, rng=np.random.default_rng(77))
    np.testing.assert_array_equal(f1.params_u, f2.params_u)
    np.testing.assert_array_equal(f1.inlier_mask, f3.inlier_mask)


def test_quadratic_with_outliers():
    rng = np.random.default_rng(14)
    uv = _uv(150, rng)
    V, h, a, b = np.array([0.8, 0.4, 0.7]), 2.5, 0.2, 0.1
    flow = planar_flow_px(uv, V, h, a, b)
    out = rng.choice(150, 40, replace=False)
    flow[out] += rng.uniform(2.0, 8.0, (40, 2)) * rng.choice([-1, 1], (40, 2))
    fit = fit_planar_flow(uv, flow, CAM, DT, model="quadratic", threshold_px=0.3, n_iterations=200, rng=0)
    assert fit.valid and fit.n_inliers == 110 and not fit.inlier_mask[out].any()
    np.testing.assert_allclose(fit.divergence_1_s, 2 * V[2] / h, rtol=1e-9)
    np.testing.assert_allclose(fit.slope_rad, np.arctan([a, b]), atol=1e-9)


# --- invalid input, rank-deficiency guard ------------------------------------------------------
def test_too_few_corners_is_invalid_with_reason():
    rng = np.random.default_rng(15)
    uv = _uv(6, rng)
    fit = fit_planar_flow(uv, linear_flow_px(uv, PU, PV), CAM, DT)
    assert not fit.valid and fit.reason.startswith("too few corners")
    assert np.isnan(fit.roughness_px) and fit.n_corners == 6


def test_collinear_corners_are_degenerate():
    t = np.linspace(0, 1, 40)
    uv = np.stack([20 + 280 * t, 30 + 180 * t], 1)  # one straight line
    fit = fit_planar_flow(uv, linear_flow_px(uv, PU, PV), CAM, DT, rng=0)
    assert not fit.valid and "degenerate" in fit.reason


def test_layout_that_determines_the_linear_but_not_the_quadratic_model():
    # Corners in two columns only: x² is a combination of 1 and x, so the quadratic design is
    # rank-deficient while the linear one is fine.
    y = np.linspace(20, 220, 20)
    uv = np.concatenate([np.stack([np.full(20, 60.0), y], 1), np.stack([np.full(20, 250.0), y], 1)])
    flow = linear_flow_px(uv, PU, PV)
    assert fit_planar_flow(uv, flow, CAM, DT, model="linear", rng=0).valid
    quad = fit_planar_flow(uv, flow, CAM, DT, model="quadratic", rng=0)
    assert not quad.valid and "degenerate" in quad.reason


def test_repeated_corners_are_excluded_from_samples_without_error():
    # Three distinct positions repeated many times (a stuck tracker): most minimal samples are
    # singular; they must be excluded (np.linalg.solve would raise), not crash the loop.
    uv = np.repeat(np.array([[50.0, 40.0], [270.0, 60.0], [160.0, 210.0]]), 10, axis=0)
    fit = fit_planar_flow(uv, linear_flow_px(uv, PU, PV), CAM, DT, rng=0)
    assert fit.valid and fit.roughness_px < 1e-12
    np.testing.assert_allclose(fit.params_u, PU, atol=1e-12)


def test_rank_deficient_inlier_set_is_invalid():
    # 12 corners on a line agree on one model; 8 scattered corners are far off it and from each
    # other. The inliers then lie on a line: the refit is rank-deficient and must say so.
    t = np.linspace(0, 1, 12)
    line = np.stack([30 + 260 * t, 120 + 0 * t], 1)
    rng = np.random.default_rng(16)
    scat = _uv(8, rng)
    uv = np.concatenate([line, scat])
    flow = linear_flow_px(uv, PU, PV)
    flow[12:] += rng.uniform(20, 40, (8, 2)) * rng.choice([-1, 1], (8, 2))
    fit = fit_planar_flow(uv, flow, CAM, DT, threshold_px=0.5, n_iterations=300, rng=0)
    assert not fit.valid and "rank-deficient" in fit.reason


def test_flow_without_any_planar_consensus_is_invalid():
    rng = np.random.default_rng(19)
    uv = _uv(40, rng)
    flow = rng.uniform(20, 40, (40, 2)) * rng.choice([-1, 1], (40, 2))
    fit = fit_planar_flow(uv, flow, CAM, DT, threshold_px=0.5, rng=0)
    assert not fit.valid and fit.reason.startswith("no consensus")


def test_non_finite_flow_and_bad_dt_are_invalid():
    rng = np.random.default_rng(17)
    uv = _uv(30, rng)
    flow = linear_flow_px(uv, PU, PV)
    flow[4, 1] = np.nan
    fit = fit_planar_flow(uv, flow, CAM, DT)
    assert not fit.valid and fit.reason.startswith("non-finite") and fit.inlier_mask.shape == (30,)
    fit = fit_planar_flow(uv, linear_flow_px(uv, PU, PV), CAM, 0.0)
    assert not fit.valid and "dt_s" in fit.reason


@pytest.mark.parametrize(
    "kwargs",
    [{"model": "cubic"}, {"threshold_px": 0.0}, {"threshold_px": np.nan}, {"n_iterations": 0},
     {"min_corners": 2}, {"model": "quadratic", "min_corners": 4}],
)
def test_configuration_errors_raise(kwargs):
    rng = np.random.default_rng(18)
    uv = _uv(30, rng)
    with pytest.raises(ValueError):
        fit_planar_flow(uv, linear_flow_px(uv, PU, PV), CAM, DT, **kwargs)


def test_shape_mismatch_raises():
    with pytest.raises(ValueError, match="points_px and flow_px"):
        fit_planar_flow(np.zeros((10, 2)), np.zeros((9, 2)), CAM, DT)
