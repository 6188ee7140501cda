r"""Robust fit of the planar flow model; surface roughness ε*, divergence, ventral flow, slope.

Ho et al. (2015, section II-A), with the derivation and sign conventions spelled out.

Model
-----
Camera frame (OpenCV: x right, y down, z along the optical axis), normalised image coordinates
``x = (u - cx) / fx``, ``y = (v - cy) / fy`` of *ideal pinhole* pixels (distortion removed), flow
of derotated tracks (pure translation, see :mod:`mav_ssl.flow.derotate`) in normalised units per
frame interval, i.e. ``flow_px / f``.

The camera translates with velocity ``V`` (camera frame) over the plane ``Z = h + a X + b Y``
(``h`` = distance to the plane along the optical axis; ``a = dZ/dX``, ``b = dZ/dY``: the surface
recedes toward +x when ``a > 0``). With ``X = xZ, Y = yZ`` the plane is
``1/Z = (1 - a x - b y) / h``. A static point moves relative to the camera with ``-V``, so
``dx/dt = (-Vx + x Vz) / Z`` and ``dy/dt = (-Vy + y Vz) / Z``. With ``ω = V / h`` this is the
paper's eqs. (1)-(2)::

    u = -ωx + (ωx a + ωz) x + ωx b y - a ωz x² - b ωz x y
    v = -ωy + ωy a x + (ωy b + ωz) y - b ωz y² - a ωz x y

fitted as eq. (3)-(4), ``u = pu · [1, x, y, x², xy]``, ``v = pv · [1, x, y, y², xy]`` ("quadratic"),
or with the second-order terms dropped, ``u = pu · [1, x, y]``, ``v = pv · [1, x, y]`` ("linear").

Derived quantities (per frame → per second by dividing by ``dt_s``)
-------------------------------------------------------------------
* ventral flow ``(ωx, ωy) = (-pu[0], -pv[0])`` (the paper's "ωx = pu1" omits the sign of eq. 1);
* ``(a, b, ωz)`` by weighted least squares on ``pu[1] = ωx a + ωz``, ``pu[2] = ωx b``,
  ``pv[1] = ωy a``, ``pv[2] = ωy b + ωz`` (and, quadratic, ``pu[3] = -a ωz``, ``pu[4] = -b ωz``,
  ``pv[3] = -b ωz``, ``pv[4] = -a ωz``; Gauss-Newton), weighting each coefficient by its
  standard error from the fit;
* divergence ``D = 2 ωz / dt`` (1/s), positive when approaching the surface (descending with a
  downward camera), time to contact ``τ = 2 / D = h / Vz``. The paper's ``D = pu[1] + pv[2]``
  equals ``2 ωz + ωx a + ωy b``: biased by slope under lateral motion; it is reported as
  ``divergence_paper_1_s`` for comparison;
* slope angles ``(atan a, atan b)``, observable only with enough ventral flow (or, quadratic, also
  with descent): reported as NaN with ``slope_observable=False`` when their standard error
  would exceed ``max_slope_std_rad``;
* roughness ``ε* = ε_u + ε_v`` (eq. 5): the mean absolute residual of u plus that of v, over
  **all** tracked corners, with the final (refit) parameters, in px per frame; and
  ``roughness_rel = ε* / mean |flow|``, which does not grow with speed.

Robust estimation
-----------------
RANSAC with one minimal sample for u and v jointly (3 corners linear, 5 quadratic), all
hypotheses solved at once (batched ``np.linalg.solve``). A sample whose design matrix is nearly
singular (Hadamard ratio ``|det A| / Π ||A_j||`` below ``min_sample_conditioning``: collinear or
repeated corners) is excluded before solving: the rank-deficiency guard. MSAC score
``Σ min(r², T²)``, ``r² = ru² + rv²`` in px². Inliers of the best hypothesis (``r <= T``) are
refit by least squares (rank- and leverage-checked), the inliers recomputed with the refit parameters and, if
they changed, refit once more.

Paparazzi's C implementation (``linear_flow_fit.c``) has four bugs that the tests pin down:
threshold and iteration count swapped at the call, the final error computed with the last
sample's parameters instead of the chosen ones, integer ``abs`` on float residuals, and an inlier
test on signed residuals.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..camera import CameraModel

__all__ = ["FlowFit", "fit_planar_flow", "MODELS"]

#: Model name → number of parameters per flow component.
MODELS = {"linear": 3, "quadratic": 5}


@dataclass(frozen=True, eq=False)
class FlowFit:
    """Result of :func:`fit_planar_flow`.

    Attributes
    ----------
    model : "linear" or "quadratic".
    params_u, params_v : (k,) float64, coefficients of [1, x, y(, x², xy)] and [1, x, y(, y², xy)]
        in normalised image units per frame interval.
    roughness_px : ε* (eq. 5), mean |ru| + mean |rv| over all corners, px per frame.
    roughness_rel : ε* / mean_flow_px (dimensionless); NaN when the mean flow is zero.
    mean_flow_px : mean length of the flow vectors, px per frame.
    divergence_1_s : D = 2 ωz / dt (1/s), slope-corrected; > 0 when approaching the surface.
    divergence_paper_1_s : (pu[1] + pv[2]) / dt, the paper's estimator (biased by slope × ventral).
    time_to_contact_s : 2 / D (s) = h / Vz; negative when receding, inf when D == 0.
    ventral_flow_1_s : (2,) (Vx/h, Vy/h) in the camera frame (1/s).
    slope_rad : (2,) (atan a, atan b), camera frame; NaN when not observable.
    slope_std_rad : (2,) standard errors of slope_rad (from the fit residuals, floor
        ``flow_noise_px``); inf when not observable.
    slope_observable : bool.
    n_corners : corners given; n_inliers : corners the final parameters were fit on.
    inlier_mask : (N,) bool, those corners (residual length <= threshold_px).
    residuals_px : (N, 2) float64, measured minus modelled flow, px per frame.
    dt_s : frame interval (s).
    valid : bool; reason : str, empty when valid.
    """

    model: str
    params_u: np.ndarray
    params_v: np.ndarray
    roughness_px: float
    roughness_rel: float
    mean_flow_px: float
    divergence_1_s: float
    divergence_paper_1_s: float
    time_to_contact_s: float
    ventral_flow_1_s: np.ndarray
    slope_rad: np.ndarray
    slope_std_rad: np.ndarray
    slope_observable: bool
    n_corners: int
    n_inliers: int
    inlier_mask: np.ndarray
    residuals_px: np.ndarray
    dt_s: float
    valid: bool
    reason: str = ""

    @classmethod
    def invalid(cls, reason: str, model: str, n_corners: int, dt_s: float) -> "FlowFit":
        k = MODELS[model]
        nan = float("nan")
        return cls(model, np.full(k, np.nan), np.full(k, np.nan), nan, nan, nan, nan, nan, nan,
                   np.full(2, np.nan), np.full(2, np.nan), np.full(2, np.inf), False, int(n_corners), 0,
                   np.zeros(n_corners, bool), np.full((n_corners, 2), np.nan), float(dt_s), False, reason)


def _designs(x: np.ndarray, y: np.ndarray, model: str) -> tuple[np.ndarray, np.ndarray]:
    """Design matrices (N, k) of u and v: [1, x, y(, x², xy)] and [1, x, y(, y², xy)]."""
    k = MODELS[model]
    phi_u = np.empty((len(x), k))
    phi_u[:, 0] = 1.0
    phi_u[:, 1] = x
    phi_u[:, 2] = y
    if k == 3:
        return phi_u, phi_u
    phi_u[:, 4] = x * y
    phi_v = phi_u.copy()
    phi_u[:, 3] = x * x
    phi_v[:, 3] = y * y
    return phi_u, phi_v


def _solve_linear_samples(xs, ys, fus, fvs, min_ratio: float):
    """Minimal 3-corner solutions of u, v = p·[1, x, y] for (H, 3) samples, in closed form.

    Cramer's rule on the rows (1, x_i, y_i); the guard is the Hadamard ratio of that 3x3 matrix
    (as :func:`_hadamard_ratio`), computed without LAPACK. Returns ``(Pu, Pv, ok)``, (H, 3) each
    and (H,) bool; rows where ``ok`` is False are not meaningful.
    """
    dx1, dx2 = xs[:, 1] - xs[:, 0], xs[:, 2] - xs[:, 0]
    dy1, dy2 = ys[:, 1] - ys[:, 0], ys[:, 2] - ys[:, 0]
    det = dx1 * dy2 - dx2 * dy1  # = det [[1, x, y]] (twice the triangle's signed area)
    col = np.sqrt(3.0 * np.einsum("hi,hi->h", xs, xs) * np.einsum("hi,hi->h", ys, ys))
    ok = np.abs(det) >= min_ratio * col
    inv = 1.0 / np.where(ok, det, 1.0)
    out = []
    for f in (fus, fvs):
        df1, df2 = f[:, 1] - f[:, 0], f[:, 2] - f[:, 0]
        P = np.empty((len(f), 3))
        P[:, 1] = (df1 * dy2 - df2 * dy1) * inv
        P[:, 2] = (dx1 * df2 - dx2 * df1) * inv
        P[:, 0] = f[:, 0] - P[:, 1] * xs[:, 0] - P[:, 2] * ys[:, 0]
        out.append(P)
    return out[0], out[1], ok


def _hadamard_ratio(A: np.ndarray) -> np.ndarray:
    """|det A| / Π_j ||A[:, j]|| for (H, k, k) arrays: 1 for orthogonal columns, 0 if singular."""
    norms = np.prod(np.sqrt(np.einsum("hij,hij->hj", A, A)), axis=-1)
    return np.abs(np.linalg.det(A)) / np.where(norms > 0, norms, np.inf)


def _ls_fit(phi: np.ndarray, F: np.ndarray, min_ratio: float):
    """Least squares of ``F`` (N, m) on ``phi`` (N, k), with the rank-deficiency guard.

    Normal equations on the column-normalised Gram matrix ``G`` (unit diagonal). The guard is on
    its inverse's diagonal, the variance inflation factors ``1 / (1 - R_j²)``: a column that is
    (nearly) a combination of the others has a huge one; we require ``max VIF <= 1 / min_ratio²``
    (for ``min_ratio = 1e-4``, cond(G) <= ~1e8, where the normal equations still keep ~8 digits).

    Returns ``(params (k, m), std (k,), max_leverage)`` with ``std = sqrt(diag((ΦᵀΦ)⁻¹))`` (per
    unit noise) and the largest hat-matrix diagonal (1 when a single row spans a direction of the
    model), or None when the design is rank-deficient.
    """
    if len(phi) < phi.shape[1]:
        return None
    norms = np.sqrt(np.einsum("ij,ij->j", phi, phi))
    if not norms.min() > 0:
        return None
    phin = phi / norms
    try:
        G_inv = np.linalg.inv(phin.T @ phin)
    except np.linalg.LinAlgError:
        return None
    vif = np.diag(G_inv)
    if not (vif.max() <= 1.0 / min_ratio**2 and vif.min() > 0):  # NaN fails both comparisons
        return None
    params = (G_inv @ (phin.T @ F)) / norms[:, None]
    std = np.sqrt(vif) / norms
    leverage = float(np.max(np.einsum("ij,ij->i", phin @ G_inv, phin)))
    return params, std, leverage


def _well_conditioned(phi: np.ndarray, min_ratio: float) -> bool:
    return _ls_fit(phi, np.zeros((len(phi), 1)), min_ratio) is not None


def _model_coeffs(theta: np.ndarray, wx: float, wy: float, quadratic: bool) -> tuple[np.ndarray, np.ndarray]:
    """Predicted (pu1, pu2, pv1, pv2[, pu3, pu4, pv3, pv4]) and their Jacobian wrt (a, b, ωz)."""
    a, b, wz = theta
    g = [wx * a + wz, wx * b, wy * a, wy * b + wz]
    J = [[wx, 0.0, 1.0], [0.0, wx, 0.0], [wy, 0.0, 0.0], [0.0, wy, 1.0]]
    if quadratic:
        g += [-a * wz, -b * wz, -b * wz, -a * wz]
        J += [[-wz, 0.0, -a], [0.0, -wz, -b], [0.0, -wz, -b], [-wz, 0.0, -a]]
    return np.array(g), np.array(J)


def _solve_surface_linear(pu, pv, su, sv, max_slope_std: float):
    """:func:`_solve_surface` for the linear model, on Python floats (the 3x3 normal equations in
    closed form: numpy's per-call overhead would cost more than the arithmetic)."""
    wx, wy = -float(pu[0]), -float(pv[0])
    o1, o2, o3, o4 = float(pu[1]), float(pu[2]), float(pv[1]), float(pv[2])
    q1, q2, q3, q4 = (1.0 / float(v) ** 2 for v in (su[1], su[2], sv[1], sv[2]))
    # Rows (a, b, ωz): pu1 = [wx, 0, 1], pu2 = [0, wx, 0], pv1 = [wy, 0, 0], pv2 = [0, wy, 1].
    a00, a11, a22 = q1 * wx * wx + q3 * wy * wy, q2 * wx * wx + q4 * wy * wy, q1 + q4
    a02, a12 = q1 * wx, q4 * wy
    r0, r1, r2 = q1 * wx * o1 + q3 * wy * o3, q2 * wx * o2 + q4 * wy * o4, q1 * o1 + q4 * o4
    c00, c11, c22 = a11 * a22 - a12 * a12, a00 * a22 - a02 * a02, a00 * a11  # cofactors (a01 = 0)
    c01, c02, c12 = a02 * a12, -a11 * a02, -a00 * a12
    det = a00 * c00 + a02 * c02
    scale = a00 * a11 * a22
    if not (scale > 0 and det > 1e-12 * scale):  # no ventral flow: a and b not in the equations
        wz_flat = (q1 * o1 + q4 * o4) / (q1 + q4)
        return np.array([np.nan, np.nan, wz_flat]), np.full(2, np.inf), False
    a = (c00 * r0 + c01 * r1 + c02 * r2) / det
    b = (c01 * r0 + c11 * r1 + c12 * r2) / det
    wz = (c02 * r0 + c12 * r1 + c22 * r2) / det
    slope_std = np.array([math.sqrt(c00 / det) / (1.0 + a * a), math.sqrt(c11 / det) / (1.0 + b * b)])
    if not slope_std.max() <= max_slope_std:
        wz_flat = (q1 * o1 + q4 * o4) / (q1 + q4)
        return np.array([np.nan, np.nan, wz_flat]), np.full(2, np.inf), False
    return np.array([a, b, wz]), slope_std, True


def _solve_surface(pu, pv, su, sv, quadratic: bool, max_slope_std: float):
    """(a, b, ωz), slope standard errors and observability from the fitted coefficients.

    ``su, sv``: standard errors of ``pu, pv`` (normalised units per frame).
    """
    if not quadratic:
        return _solve_surface_linear(pu, pv, su, sv, max_slope_std)
    wx, wy = -pu[0], -pv[0]
    if quadratic:
        obs = np.array([pu[1], pu[2], pv[1], pv[2], pu[3], pu[4], pv[3], pv[4]])
        std = np.array([su[1], su[2], sv[1], sv[2], su[3], su[4], sv[3], sv[4]])
    else:
        obs = np.array([pu[1], pu[2], pv[1], pv[2]])
        std = np.array([su[1], su[2], sv[1], sv[2]])
    w = 1.0 / std
    # Start from the flat-surface solution (the paper's divergence), then Gauss-Newton on the
    # normal equations; for the linear model the problem is linear and one step is exact.
    theta = np.array([0.0, 0.0, 0.5 * (pu[1] + pv[2])])
    cov = None
    for it in range(20 if quadratic else 1):
        g, J = _model_coeffs(theta, wx, wy, quadratic)
        JW = J * w[:, None]
        try:
            cov = np.linalg.inv(JW.T @ JW)
        except np.linalg.LinAlgError:  # exactly singular: no ventral flow (nor descent)
            cov = None
            break
        step = cov @ (JW.T @ ((obs - g) * w))
        theta = theta + step
        if np.all(np.abs(step) < 1e-13):
            break
    if cov is not None and quadratic:
        _, J = _model_coeffs(theta, wx, wy, quadratic)
        JW = J * w[:, None]
        try:
            cov = np.linalg.inv(JW.T @ JW)
        except np.linalg.LinAlgError:
            cov = None
    ab_std = np.full(2, np.inf) if cov is None else np.sqrt(np.maximum(np.diag(cov)[:2], 0.0))
    # Slope standard error in angle: d(atan a) = da / (1 + a²).
    slope_std = ab_std / (1.0 + theta[:2] ** 2)
    observable = bool(slope_std.max() <= max_slope_std)  # False for NaN and inf too
    if not observable:
        # Without slope information the only sound divergence is the flat one (a = b = 0).
        wz_flat = np.sum(w[[0, 3]] ** 2 * obs[[0, 3]]) / np.sum(w[[0, 3]] ** 2)
        return np.array([np.nan, np.nan, wz_flat]), np.full(2, np.inf), False
    return theta, slope_std, True


def fit_planar_flow(
    points_px: np.ndarray,
    flow_px: np.ndarray,
    camera: CameraModel,
    dt_s: float,
    *,
    model: str = "linear",
    threshold_px: float = 1.0,
    n_iterations: int = 100,
    min_corners: int | None = None,
    min_sample_conditioning: float = 1e-4,
    max_leverage: float = 0.99,
    max_slope_std_rad: float = np.radians(3.0),
    flow_noise_px: float = 0.05,
    rng=None,
) -> FlowFit:
    """Fit the planar flow model robustly and derive ε*, divergence, ventral flow and slope.

    Parameters
    ----------
    points_px : (N, 2) ideal pinhole pixel positions in the first frame (``DerotatedFlow.points0_px``).
    flow_px : (N, 2) derotated flow (px per frame interval).
    camera : provides ``K`` (the normalisation); distortion must already be removed.
    dt_s : frame interval (s), for the per-second quantities.
    model : "linear" (u, v = p·[1, x, y]) or "quadratic" (paper eqs. 3-4).
    threshold_px : MSAC/inlier threshold T on the residual length (px per frame).
    n_iterations : RANSAC hypotheses (minimal samples).
    min_corners : fewer corners → invalid; default 10 (linear), 15 (quadratic).
    min_sample_conditioning : rank-deficiency guard on samples, design refits and the layout.
    max_leverage : the refit is rank-deficient in effect when one inlier's leverage exceeds this
        (removing it would leave the model undetermined).
    max_slope_std_rad : slope reported only if its standard error is at most this.
    flow_noise_px : floor of the flow noise used for the slope's standard error (tracker accuracy).
    rng : seed or ``numpy.random.Generator`` for the sampling. In a loop pass one Generator,
        seeded once: building a new one per frame costs ~50 µs (and None is not reproducible).

    Returns
    -------
    FlowFit; ``valid=False`` with a reason for too few corners, non-finite input, a degenerate
    corner layout, no well-conditioned sample, too few inliers or a rank-deficient refit.

    Raises
    ------
    ValueError for bad configuration or arrays of the wrong shape.
    """
    if model not in MODELS:
        raise ValueError(f"model must be one of {sorted(MODELS)}, got {model!r}")
    k = MODELS[model]
    if not (np.isfinite(threshold_px) and threshold_px > 0):
        raise ValueError(f"threshold_px must be finite and > 0, got {threshold_px}")
    if int(n_iterations) != n_iterations or n_iterations < 1:
        raise ValueError(f"n_iterations must be an integer >= 1, got {n_iterations!r}")
    if min_corners is None:
        min_corners = 10 if model == "linear" else 15
    if int(min_corners) != min_corners or min_corners < k:
        raise ValueError(f"min_corners={min_corners!r} should be an integer >= {k} for the {model} model")
    if not 0 < max_leverage < 1:
        raise ValueError(f"max_leverage must be in (0, 1), got {max_leverage}")
    if not 0 < min_sample_conditioning < 1:
        raise ValueError(f"min_sample_conditioning must be in (0, 1), got {min_sample_conditioning}")
    if not max_slope_std_rad > 0 or not flow_noise_px >= 0:
        raise ValueError(f"need max_slope_std_rad > 0 and flow_noise_px >= 0, got {max_slope_std_rad}, {flow_noise_px}")
    pts = np.asarray(points_px, dtype=np.float64)
    flow = np.asarray(flow_px, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or flow.shape != pts.shape:
        raise ValueError(f"points_px and flow_px must both be (N, 2), got {pts.shape} and {flow.shape}")
    n = len(pts)
    dt = float(dt_s)
    if not (np.isfinite(dt) and dt > 0):
        return FlowFit.invalid(f"bad frame interval dt_s={dt_s}", model, n, dt)
    if not (np.isfinite(pts).all() and np.isfinite(flow).all()):
        bad = ~(np.isfinite(pts).all(axis=1) & np.isfinite(flow).all(axis=1))
        return FlowFit.invalid(f"non-finite points or flow in {int(bad.sum())} of {n} corners", model, n, dt)
    if n < min_corners:
        return FlowFit.invalid(f"too few corners: {n} < {min_corners}", model, n, dt)

    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    x = (pts[:, 0] - cx) / fx
    y = (pts[:, 1] - cy) / fy
    fxy = np.array([fx, fy])
    fuv = flow / fxy  # (N, 2) normalised flow per frame
    fu, fv = fuv[:, 0], fuv[:, 1]
    phi_u, phi_v = _designs(x, y, model)
    linear = model == "linear"  # then phi_u is phi_v: one design, u and v as two right-hand sides

    def degenerate_layout() -> bool:
        return not (_well_conditioned(phi_u, min_sample_conditioning)
                    and (linear or _well_conditioned(phi_v, min_sample_conditioning)))

    layout_reason = f"degenerate corner layout (collinear or repeated corners) for the {model} model"

    # --- hypotheses: one minimal sample gives both pu and pv ---------------------------------
    rng = np.random.default_rng(rng)
    idx = rng.integers(0, n, size=(int(n_iterations), k))  # repeats are caught by the guard below
    if linear:
        Pu, Pv, ok = _solve_linear_samples(x[idx], y[idx], fu[idx], fv[idx], min_sample_conditioning)
    else:
        Au, Av = phi_u[idx], phi_v[idx]  # (H, k, k)
        ok = (_hadamard_ratio(Au) >= min_sample_conditioning) & (_hadamard_ratio(Av) >= min_sample_conditioning)
    if not ok.any():
        if degenerate_layout():
            return FlowFit.invalid(layout_reason, model, n, dt)
        return FlowFit.invalid(f"no well-conditioned minimal sample in {n_iterations} draws", model, n, dt)
    idx = idx[ok]
    if linear:
        Pu, Pv = Pu[ok], Pv[ok]
    else:
        Pu = np.linalg.solve(Au[ok], fu[idx][..., None])[..., 0]  # (H, k)
        Pv = np.linalg.solve(Av[ok], fv[idx][..., None])[..., 0]
    # Residuals of every corner under every hypothesis, (2, H, N) in px, in float32 (plenty for
    # scoring; the refit below works in float64): one matmul per design.
    flow32 = flow.T.astype(np.float32)  # (2, N) px
    if linear:
        P = np.concatenate([Pu * fx, Pv * fy]).astype(np.float32)  # (2H, k) px
        R = (P @ phi_u.T.astype(np.float32)).reshape(2, len(Pu), n)
    else:
        R = np.stack([(Pu * fx).astype(np.float32) @ phi_u.T.astype(np.float32),
                      (Pv * fy).astype(np.float32) @ phi_v.T.astype(np.float32)])
    R -= flow32[:, None, :]
    R *= R
    r2 = R[0] + R[1]  # (H, N) squared residual length, px²
    T2 = float(threshold_px) ** 2
    score = np.minimum(r2, T2).sum(axis=1)  # MSAC
    best = int(np.argmin(score))
    inliers = r2[best] <= T2  # squared length: the absolute value is built in

    # --- refit on the inliers, re-select the inliers once with the refit parameters ----------
    for round_ in range(2):
        n_in = int(inliers.sum())
        if n_in < k + 1:
            return FlowFit.invalid(f"no consensus: the best of {len(idx)} samples has {n_in} inliers", model, n, dt)
        if linear:
            fit_uv = _ls_fit(phi_u[inliers], fuv[inliers], min_sample_conditioning)
            fits = None if fit_uv is None else ((fit_uv[0][:, 0], fit_uv[1], fit_uv[2]),
                                                (fit_uv[0][:, 1], fit_uv[1], fit_uv[2]))
        else:
            fu_fit = _ls_fit(phi_u[inliers], fu[inliers, None], min_sample_conditioning)
            fv_fit = _ls_fit(phi_v[inliers], fv[inliers, None], min_sample_conditioning)
            fits = None if fu_fit is None or fv_fit is None else (
                (fu_fit[0][:, 0], fu_fit[1], fu_fit[2]), (fv_fit[0][:, 0], fv_fit[1], fv_fit[2]))
        if fits is None:
            if degenerate_layout():
                return FlowFit.invalid(layout_reason, model, n, dt)
            return FlowFit.invalid(
                f"rank-deficient inlier set: {n_in} inliers do not determine the {model} model", model, n, dt)
        (pu, su, lev_u), (pv, sv, lev_v) = fits
        if max(lev_u, lev_v) > max_leverage:
            # One corner alone spans a direction of the model (e.g. collinear inliers plus one
            # outlier that the sample happened to include): that direction is not measured.
            return FlowFit.invalid(
                f"rank-deficient inlier set: without its most influential corner the {n_in} inliers "
                f"do not determine the {model} model", model, n, dt)
        # Residuals of ALL corners with the refit parameters (not those of any sample), (N, 2) px.
        if linear:
            residuals = (fuv - phi_u @ fit_uv[0]) * fxy
        else:
            residuals = np.empty((n, 2))
            residuals[:, 0] = (fu - phi_u @ pu) * fx
            residuals[:, 1] = (fv - phi_v @ pv) * fy
        new_inliers = np.einsum("ij,ij->i", residuals, residuals) <= T2
        if round_ == 1 or np.array_equal(new_inliers, inliers):
            break
        inliers = new_inliers  # `inliers` stays the set the final parameters were fit on

    # Eq. (5): ε* = ε_u + ε_v, each the sum of absolute residuals over all tracked corners / N.
    roughness = float(np.abs(residuals).mean(axis=0).sum())
    mean_flow = float(np.sqrt(np.einsum("ij,ij->i", flow, flow)).mean())
    roughness_rel = roughness / mean_flow if mean_flow > 0 else float("nan")

    # Flow noise for the weights and uncertainty of the surface solution.
    n_in = int(inliers.sum())
    dof = max(2 * n_in - 2 * k, 1)
    sigma_px = max(float(np.sqrt(np.sum(residuals[inliers] ** 2) / dof)), flow_noise_px, 1e-12)
    theta, slope_std, observable = _solve_surface(pu, pv, su * sigma_px / fx, sv * sigma_px / fy,
                                                  model == "quadratic", float(max_slope_std_rad))
    a, b, wz = theta
    D = 2.0 * wz / dt
    tau = 2.0 / D if D != 0 else float("inf")
    return FlowFit(
        model=model,
        params_u=pu,
        params_v=pv,
        roughness_px=roughness,
        roughness_rel=float(roughness_rel),
        mean_flow_px=mean_flow,
        divergence_1_s=float(D),
        divergence_paper_1_s=float((pu[1] + pv[2]) / dt),
        time_to_contact_s=float(tau),
        ventral_flow_1_s=np.array([-pu[0], -pv[0]]) / dt,
        slope_rad=np.arctan(np.array([a, b])),
        slope_std_rad=slope_std,
        slope_observable=observable,
        n_corners=n,
        n_inliers=n_in,
        inlier_mask=inliers.copy(),
        residuals_px=residuals,
        dt_s=dt,
        valid=True,
        reason="",
    )
