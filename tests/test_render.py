"""The renderer against closed-form geometry, brute-force ray marching and its own promises."""
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from mav_ssl.camera import CameraModel, camera_pose
from mav_ssl.geometry import euler_to_R
from mav_ssl.sim import (
    Box,
    Cylinder,
    GroundSpec,
    Lighting,
    Patch,
    Renderer,
    Scenario,
    load_scenario,
    raycast,
)
from mav_ssl.sim.render import ID_GROUND
from mav_ssl.sim.textures import build_mip, load_texture_image

TEX = Path(__file__).resolve().parents[1] / "mav_ssl" / "sim" / "data" / "textures"
GRASS, BRICK, GRAVEL, WOOD = TEX / "grass.png", TEX / "brick.png", TEX / "gravel.png", TEX / "table_wood.jpg"
NO_NOISE = Lighting(noise_std=0.0)
CAM = CameraModel.default()


def world(obstacles=(), *, slope=(0.0, 0.0), altitude_m=0.0, patches=(), ground_tex=GRASS, scale=0.005, lighting=NO_NOISE):
    ground = GroundSpec(ground_tex, scale, slope_north=slope[0], slope_east=slope[1], altitude_m=altitude_m)
    return Scenario("test", "", ground, tuple(patches), tuple(obstacles), lighting)


def box(n, e, sx, sy, h, *, yaw=0.0, base=0.0, tex=BRICK):
    return Box(north_m=n, east_m=e, size_m=(sx, sy), height_m=h, texture=tex, scale_m_px=0.005, yaw_deg=yaw, base_m=base)


def cyl(n, e, r, h, *, base=0.0, tex=WOOD):
    return Cylinder(north_m=n, east_m=e, radius_m=r, height_m=h, texture=tex, scale_m_px=0.004, base_m=base)


def nadir_pose(n, e, h, yaw=0.0):
    """Level camera looking straight down from ``h`` m above flat ground, image top to yaw."""
    return camera_pose(np.array([n, e, -h]), euler_to_R(0.0, 0.0, yaw), CAM)


def uv_grid(cam):
    u, v = np.meshgrid(np.arange(cam.width_px, dtype=float), np.arange(cam.height_px, dtype=float))
    return np.stack([u.ravel(), v.ravel()], 1)


def subpixel_peak(resp):
    """Location (x, y) of the maximum of a correlation map, refined by a parabola per axis."""
    _, _, _, (x, y) = cv2.minMaxLoc(resp)

    def refine(a, b, c):
        d = a - 2 * b + c
        return 0.0 if d == 0 else 0.5 * (a - c) / d

    dx = refine(resp[y, x - 1], resp[y, x], resp[y, x + 1])
    dy = refine(resp[y - 1, x], resp[y, x], resp[y + 1, x])
    return x + dx, y + dy


# -- ground ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "cam, slope, rpy_deg, c_ned",
    [
        (CAM, (0.0, 0.0), (3.0, -4.0, 30.0), (2.0, -3.0, -6.0)),
        (CAM, (0.15, -0.1), (-10.0, 8.0, -120.0), (40.0, 25.0, -12.0)),  # far from the origin, sloped
        (CameraModel.from_fov(dist=[-0.25, 0.08, 0.001, -0.001, 0.0]), (0.05, 0.2), (5.0, 5.0, 10.0), (-7.0, 1.0, -3.0)),
    ],
)
def test_every_ground_pixel_is_the_ray_plane_intersection(cam, slope, rpy_deg, c_ned):
    sc = world(slope=slope, altitude_m=0.3)
    R_ned_cam = euler_to_R(*np.radians(rpy_deg)) @ cam.R_body_cam
    c = np.array(c_ned)
    res = Renderer(sc, cam).render(R_ned_cam, c, noise=False)
    # independent closed form, float64: CameraModel.ground_intersection on every pixel centre
    pts, _ = cam.ground_intersection(uv_grid(cam), R_ned_cam, c, sc.ground_plane)
    pts = pts.reshape(cam.height_px, cam.width_px, 3)
    assert np.all(res.obstacle_id == -1)
    rng_m = np.linalg.norm(pts - c, axis=-1)
    np.testing.assert_allclose(res.points_ned, pts, atol=2e-5 * rng_m.max() + 1e-5, rtol=0)
    depth = (pts - c) @ R_ned_cam[:, 2]  # z along the optical axis
    np.testing.assert_allclose(res.depth_m, depth, rtol=2e-6 * 10, atol=1e-5)
    np.testing.assert_allclose(res.height_above_ground_m, 0.0, atol=2e-5 * rng_m.max())


def test_marker_patch_appears_where_the_camera_model_projects_it(tmp_path):
    dark, white = tmp_path / "dark.png", tmp_path / "white.png"
    cv2.imwrite(str(dark), np.full((64, 64), 40, np.uint8))
    cv2.imwrite(str(white), np.full((64, 64), 250, np.uint8))
    n0, e0 = 1.3, -0.7
    marker = Patch(white, 0.01, (n0 - 0.1, n0 + 0.1), (e0 - 0.1, e0 + 0.1))
    sc = world(patches=[marker], ground_tex=dark, scale=0.01)
    R_ned_body = euler_to_R(np.radians(6.0), np.radians(-9.0), np.radians(40.0))
    R_ned_cam, c = camera_pose(np.array([0.0, 0.0, -4.0]), R_ned_body, CAM)
    res = Renderer(sc, CAM).render(R_ned_cam, c, noise=False)
    (uv,), (front,) = CAM.project_ned(np.array([[n0, e0, 0.0]]), R_ned_cam, c)
    assert front
    ys, xs = np.nonzero(res.gray > 150)
    assert 150 < xs.size < 600  # a 0.2 m square at ~4.5 m is ~15-20 px wide
    # the centroid of a small perspective square is its centre's projection to << 0.1 px
    assert xs.mean() == pytest.approx(uv[0], abs=0.2)
    assert ys.mean() == pytest.approx(uv[1], abs=0.2)
    # and the ground truth at the nearest pixel is that point to within one pixel footprint
    p = res.points_ned[int(round(uv[1])), int(round(uv[0]))]
    assert np.hypot(p[0] - n0, p[1] - e0) < 4.5 / CAM.fx
    assert res.obstacle_id[int(round(uv[1])), int(round(uv[0]))] == -1  # a patch is ground


# -- boxes ----------------------------------------------------------------------------------------
def test_box_top_depth_height_and_flow_parallax():
    h, H, d = 6.0, 2.0, 0.3
    sc = world([box(0.0, 0.0, 1.2, 1.2, H)])
    r = Renderer(sc, CAM)
    a = r.render(*nadir_pose(0.0, 0.0, h), noise=False)
    b = r.render(*nadir_pose(0.0, d, h), noise=False)  # moved east by d
    cy, cx = 120, 160
    assert a.obstacle_id[cy, cx] == 0
    assert a.depth_m[cy, cx] == pytest.approx(h - H, abs=1e-5)
    assert a.height_above_ground_m[cy, cx] == pytest.approx(H, abs=1e-5)
    top = a.obstacle_id == 0
    np.testing.assert_allclose(a.depth_m[top], h - H, atol=1e-5)  # nadir: the sides are hidden
    # the top is a square of side f·1.2/(h-H) pixels
    assert top.sum() == pytest.approx((CAM.fx * 1.2 / (h - H)) ** 2, rel=0.03)
    # image motion of the box top: f·d/(h-H); of the ground: f·d/h (camera x = east at yaw 0,
    # so moving east shifts the content to the left)
    ga, gb = a.gray.astype(np.float32), b.gray.astype(np.float32)
    tpl = ga[cy - 25 : cy + 25, cx - 25 : cx + 25]
    x, y = subpixel_peak(cv2.matchTemplate(gb, tpl, cv2.TM_CCOEFF_NORMED))
    assert (cx - 25) - x == pytest.approx(CAM.fx * d / (h - H), abs=0.25)
    assert y == pytest.approx(cy - 25, abs=0.25)
    tpl = ga[5:45, 260:310]  # ground, right of the box
    assert not (a.obstacle_id[5:45, 260:310] >= 0).any()
    x, y = subpixel_peak(cv2.matchTemplate(gb, tpl, cv2.TM_CCOEFF_NORMED))
    assert 260 - x == pytest.approx(CAM.fx * d / h, abs=0.25)


def test_box_side_and_corners_from_an_oblique_view():
    """A yawed box seen at an angle: every obstacle pixel lies on that box's surface, every
    ground pixel's ray misses it (checked by brute-force ray marching, not the renderer's slab test)."""
    bx = box(3.0, 1.0, 2.0, 1.0, 1.5, yaw=30.0)
    cy_ = cyl(2.0, -1.2, 0.6, 2.5)
    sc = world([bx, cy_])
    R_ned_body = euler_to_R(np.radians(-5.0), np.radians(45.0), np.radians(5.0))
    R_ned_cam, c = camera_pose(np.array([-2.0, 0.0, -6.0]), R_ned_body, CAM)
    res = Renderer(sc, CAM).render(R_ned_cam, c, noise=False)
    ids = res.obstacle_id
    assert (ids == 0).sum() > 3000 and (ids == 1).sum() > 3000

    # obstacle pixels lie on the solids' surfaces
    ps = res.points_ned[ids == 0].astype(np.float64)
    cs, sn = np.cos(np.radians(30.0)), np.sin(np.radians(30.0))
    x = cs * (ps[:, 0] - 3.0) + sn * (ps[:, 1] - 1.0)
    y = -sn * (ps[:, 0] - 3.0) + cs * (ps[:, 1] - 1.0)
    alt = -ps[:, 2]
    tol = 2e-4
    inside = (np.abs(x) <= 1.0 + tol) & (np.abs(y) <= 0.5 + tol) & (alt >= -tol) & (alt <= 1.5 + tol)
    on_face = (np.abs(np.abs(x) - 1.0) < tol) | (np.abs(np.abs(y) - 0.5) < tol) | (np.abs(alt - 1.5) < tol)
    assert inside.all() and on_face.all()
    assert (np.abs(alt - 1.5) < tol).any() and (np.abs(alt - 1.5) > 0.05).any()  # top and a side seen
    np.testing.assert_allclose(res.height_above_ground_m[ids == 0], alt, atol=1e-4)
    pc = res.points_ned[ids == 1].astype(np.float64)
    rho = np.hypot(pc[:, 0] - 2.0, pc[:, 1] + 1.2)
    alt_c = -pc[:, 2]
    on_side = np.abs(rho - 0.6) < tol
    on_top = (np.abs(alt_c - 2.5) < tol) & (rho <= 0.6 + tol)
    assert (on_side | on_top).all() and on_side.any() and on_top.any()

    # ground pixels: march along a subsample of their rays; no sample may be inside a solid
    gy, gx = np.nonzero(ids[::3, ::3] == -1)
    pts = res.points_ned[::3, ::3][gy, gx].astype(np.float64)
    s = np.linspace(0.0, 0.999, 400)[:, None, None]
    samples = c + s * (pts - c)  # (400, n, 3)
    xs = cs * (samples[..., 0] - 3.0) + sn * (samples[..., 1] - 1.0)
    ys = -sn * (samples[..., 0] - 3.0) + cs * (samples[..., 1] - 1.0)
    in_box = (np.abs(xs) < 1.0 - 1e-3) & (np.abs(ys) < 0.5 - 1e-3) & (-samples[..., 2] < 1.5 - 1e-3)
    in_cyl = (np.hypot(samples[..., 0] - 2.0, samples[..., 1] + 1.2) < 0.6 - 1e-3) & (-samples[..., 2] < 2.5 - 1e-3)
    assert not in_box.any() and not in_cyl.any()
    # and obstacle pixels' rays do enter their solid just beyond the hit (so nothing is missing)
    ob = res.points_ned[ids == 0].astype(np.float64)
    beyond = c + (ob - c) * (1.0 + 0.02 / np.linalg.norm(ob - c, axis=1, keepdims=True))
    xb = cs * (beyond[:, 0] - 3.0) + sn * (beyond[:, 1] - 1.0)
    yb = -sn * (beyond[:, 0] - 3.0) + cs * (beyond[:, 1] - 1.0)
    assert np.mean((np.abs(xb) < 1.0) & (np.abs(yb) < 0.5) & (-beyond[:, 2] < 1.5)) > 0.97


def test_floating_box_seen_from_the_side_and_from_below():
    """A table top (base 1.0 m, top 1.4 m) 5 m ahead of a level forward-looking camera at 0.5 m."""
    sc = world([box(5.0, 0.0, 1.0, 3.0, 1.4, base=1.0)])
    # forward camera: optical axis north, image x east, image y down
    R_ned_cam = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    c = np.array([0.0, 0.0, -0.5])
    res = Renderer(sc, CAM).render(R_ned_cam, c, noise=False)
    col = res.obstacle_id[:, 160]
    rows = np.flatnonzero(col == 0)
    assert rows.size > 0 and np.all(np.diff(rows) == 1)  # one contiguous run
    # the top edge of the front face (alt 1.4 at 4.5 m) is the highest table pixel; from below, the
    # bottom face is visible up to its far edge (alt 1.0 at 5.5 m), the lowest table pixel
    v_top = CAM.cy - CAM.fy * (1.4 - 0.5) / 4.5
    v_bottom_far = CAM.cy - CAM.fy * (1.0 - 0.5) / 5.5
    assert rows[0] == pytest.approx(v_top, abs=1.0)
    assert rows[-1] == pytest.approx(v_bottom_far, abs=1.0)
    front = rows[rows < CAM.cy - CAM.fy * (1.0 - 0.5) / 4.5 - 1]
    np.testing.assert_allclose(res.depth_m[front, 160], 4.5, atol=1e-5)
    # under the table we see through to the sky down to the horizon, then the ground
    assert np.all(col[rows[-1] + 2 : int(CAM.cy)] == -2)
    assert np.all(col[int(CAM.cy) + 2 :] == -1)
    assert np.all(col[: rows[0] - 1] == -2)
    # looking straight up from under the table: its bottom face, 0.5 m away, 1.0 m above ground
    R_up = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # z up, proper rotation
    assert np.linalg.det(R_up) == pytest.approx(1.0)
    res_up = Renderer(sc, CAM).render(R_up, np.array([5.0, 0.0, -0.5]), noise=False)
    assert res_up.obstacle_id[120, 160] == 0
    assert res_up.depth_m[120, 160] == pytest.approx(0.5, abs=1e-5)
    assert res_up.height_above_ground_m[120, 160] == pytest.approx(1.0, abs=1e-5)


# -- cylinders ------------------------------------------------------------------------------------
def test_cylinder_radius_and_height_closed_form():
    r_m, H = 0.5, 1.5
    sc = world([cyl(0.0, 0.0, r_m, H)])
    r = Renderer(sc, CAM)
    # from above: a disk of radius f·r/(h-H) pixels at depth h-H
    h = 5.0
    res = r.render(*nadir_pose(0.0, 0.0, h), noise=False)
    disk = res.obstacle_id == 0
    assert disk.sum() == pytest.approx(np.pi * (CAM.fx * r_m / (h - H)) ** 2, rel=0.02)
    np.testing.assert_allclose(res.depth_m[disk], h - H, atol=1e-5)
    # from the side, level, at distance D: half-width f·r/sqrt(D²-r²), nearest depth D-r,
    # top edge at v = cy - f·(H - zc)/(D - r) (the near point of the top rim)
    D, zc = 4.0, 0.6
    R_fwd = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    res = r.render(R_fwd, np.array([-D, 0.0, -zc]), noise=False)
    row = np.flatnonzero(res.obstacle_id[int(CAM.cy)] == 0)
    half = CAM.fx * r_m / np.sqrt(D**2 - r_m**2)
    assert (row[-1] - row[0] + 1) == pytest.approx(2 * half, abs=1.5)
    assert res.depth_m[int(CAM.cy), int(CAM.cx)] == pytest.approx(D - r_m, abs=1e-3)
    col = np.flatnonzero(res.obstacle_id[:, int(CAM.cx)] == 0)
    assert col[0] == pytest.approx(CAM.cy - CAM.fy * (H - zc) / (D - r_m), abs=1.0)


# -- sloped ground ------------------------------------------------------------------------------------
def test_sloped_ground_height_above_ground_and_obstacles_standing_on_it():
    slope = (0.2, -0.1)
    sc = world([box(4.0, 2.0, 1.5, 1.5, 1.0), cyl(-3.0, -2.0, 0.5, 2.0)], slope=slope)
    plane = sc.ground_plane
    r = Renderer(sc, CAM)
    for p_body, rpy in [((0.0, 0.0, -8.0), (0, 0, 0)), ((1.0, 0.0, -3.0), (0.0, 40.0, 20.0)), ((0.0, 0.0, -4.0), (0.0, -35.0, 180.0))]:
        R_ned_cam, c = camera_pose(np.array(p_body), euler_to_R(*np.radians(rpy)), CAM)
        res = r.render(R_ned_cam, c, noise=False)
        g = res.obstacle_id == -1
        assert g.any()
        np.testing.assert_allclose(res.height_above_ground_m[g], 0.0, atol=2e-4)
        p = res.points_ned[g].astype(np.float64)
        np.testing.assert_allclose(-p[:, 2], plane.altitude_at(p[:, 0], p[:, 1]), atol=2e-4)
        assert not (res.obstacle_id == -2).any()  # no gap under obstacles, no sky in these views
        # box top: altitude = ground under its centre + 1.0; hag there = that minus the local ground
        top = (res.obstacle_id == 0) & (np.abs(-res.points_ned[..., 2] - (plane.altitude_at(4.0, 2.0) + 1.0)) < 1e-3)
        if top.any():
            q = res.points_ned[top].astype(np.float64)
            np.testing.assert_allclose(
                res.height_above_ground_m[top], plane.altitude_at(4.0, 2.0) + 1.0 - plane.altitude_at(q[:, 0], q[:, 1]), atol=2e-4
            )
    # seen at a grazing angle, the box's base meets the sloped ground: in every column the pixel
    # just below its silhouette is ground, never background (no gap under an obstacle)
    R_ned_cam, c = camera_pose(
        np.array([4.0, -3.0, -(plane.altitude_at(4.0, -3.0) + 0.3)]), euler_to_R(0.0, np.radians(85.0), np.radians(90.0)), CAM
    )
    res = r.render(R_ned_cam, c, noise=False)
    cols = np.flatnonzero((res.obstacle_id == 0).any(axis=0))
    assert cols.size > 50
    for u in cols[3:-3]:  # the silhouette's side edges are slanted: a column there grazes them
        lowest = np.flatnonzero(res.obstacle_id[:, u] == 0).max()
        if lowest + 1 < CAM.height_px:
            assert res.obstacle_id[lowest + 1, u] == -1


# -- raycast ----------------------------------------------------------------------------------------
def test_raycast_rangefinder_closed_forms():
    sc = world([box(10.0, 0.0, 2.0, 2.0, 1.5)], slope=(0.0, 0.0))
    o = np.array([[0.0, 0.0, -5.0], [10.0, 0.0, -5.0], [0.0, 0.0, -5.0], [0.0, 0.0, -5.0]])
    tilt = np.radians(20.0)
    d = np.array([[0, 0, 1.0], [0, 0, 2.0], [np.sin(tilt), 0, np.cos(tilt)], [0, 0, -1.0]])
    rng_m, ids = raycast(sc, o, d)
    np.testing.assert_allclose(rng_m[:3], [5.0, 3.5, 5.0 / np.cos(tilt)], rtol=1e-12)
    assert list(ids) == [-1, 0, -1, -2] and np.isinf(rng_m[3])
    # the renderer's ground truth and the rangefinder agree (float32 vs float64 paths)
    R_ned_cam, c = nadir_pose(8.5, 0.3, 5.0)
    res = Renderer(sc, CAM).render(R_ned_cam, c, noise=False)
    uv = uv_grid(CAM)[::97]
    rays = np.concatenate([CAM.pixel_to_normalized(uv), np.ones((len(uv), 1))], 1) @ R_ned_cam.T
    rng_m, ids = raycast(sc, c, rays)
    rng2, ids2 = Renderer(sc, CAM).raycast(c, rays)
    assert np.array_equal(rng_m, rng2) and np.array_equal(ids, ids2)
    vi, ui = uv[:, 1].astype(int), uv[:, 0].astype(int)
    assert np.array_equal(ids, res.obstacle_id[vi, ui])
    np.testing.assert_allclose(rng_m, res.depth_m[vi, ui] * np.linalg.norm(rays, axis=1), rtol=1e-5)
    with pytest.raises(ValueError):
        raycast(sc, o[:1], np.zeros((1, 3)))


# -- textures and image ------------------------------------------------------------------------------
@pytest.mark.parametrize("texture, k", [(GRASS, 8), (GRAVEL, 4), (BRICK, 8)])
def test_mip_mapping_gives_the_area_average_not_aliasing(texture, k):
    """At k texture pixels per image pixel, a nadir view of the ground must look like the texture
    averaged over each pixel's footprint (what an ideal box-filter sensor integrates: lod_bias=-1),
    not like point samples."""
    scale = 0.005
    h = k * scale * CAM.fx
    sc = world(ground_tex=texture, scale=scale)
    # camera placed so that pixel (u, v) covers texels [u·k, u·k + k) × [v·k, v·k + k) of the tiled
    # texture (column = east/scale, row = -north/scale; image x = east, y = south at yaw 0)
    e_c = (CAM.cx * k + (k - 1) / 2.0) * scale
    n_c = -(CAM.cy * k + (k - 1) / 2.0) * scale
    res = Renderer(sc, CAM, lod_bias=-1.0).render(*nadir_pose(n_c, e_c, h), noise=False)
    img = load_texture_image(texture).astype(np.float32)
    mirrored = np.block([[img, img[:, ::-1]], [img[::-1], img[::-1, ::-1]]])
    big = np.tile(mirrored, (3, 3))[: CAM.height_px * k, : CAM.width_px * k]
    area = cv2.resize(big, (CAM.width_px, CAM.height_px), interpolation=cv2.INTER_AREA)
    point = big[k // 2 :: k, k // 2 :: k][: CAM.height_px, : CAM.width_px]
    corr = lambda a, b: np.corrcoef(a.ravel(), b.ravel())[0, 1]  # noqa: E731
    c_render, c_point = corr(res.gray.astype(np.float32), area), corr(point, area)
    assert c_render > 0.97
    assert c_render > c_point + 0.02
    if texture == GRASS:
        assert c_point < 0.8  # point samples of fine grass alias badly: the test can tell


def test_one_texel_per_pixel_shows_the_texture_itself():
    scale = 0.005
    sc = world(ground_tex=GRAVEL, scale=scale)
    res = Renderer(sc, CAM).render(*nadir_pose(-CAM.cy * scale, CAM.cx * scale, scale * CAM.fx), noise=False)
    img = load_texture_image(GRAVEL).astype(np.float32)[: CAM.height_px, : CAM.width_px]
    assert np.corrcoef(res.gray.astype(np.float32).ravel(), img.ravel())[0, 1] > 0.99


def test_mirror_tiling_is_seamless_at_every_level():
    img = load_texture_image(GRASS)
    tex = build_mip(img)
    for lvl, (pw, ph) in enumerate(tex.periods):
        tile = tex.levels[lvl]
        p = tex.pad
        # the wrap padding continues the tile periodically
        np.testing.assert_array_equal(tile[p:-p, :p], tile[p:-p, pw : pw + p])
        assert (pw, ph) == (2 * img.shape[1] >> lvl, 2 * img.shape[0] >> lvl)
        # the periodic tile is continuous across its seam: the jump there is like any other column step
        core = tile[p:-p, p:-p].astype(np.float32)
        seam = np.abs(core[:, 0] - core[:, -1]).mean()
        inner = np.abs(np.diff(core, axis=1)).mean()
        assert seam <= 1.5 * inner + 1.0


def test_noise_is_seeded_luminance_noise_of_the_given_std():
    sc = world(lighting=Lighting(noise_std=3.0))
    pose = nadir_pose(0.0, 0.0, 5.0)
    a = Renderer(sc, CAM, rng=7).render(*pose)
    b = Renderer(sc, CAM, rng=7).render(*pose)
    c = Renderer(sc, CAM, rng=8).render(*pose)
    clean = Renderer(sc, CAM, rng=7).render(*pose, noise=False)
    assert np.array_equal(a.image, b.image) and not np.array_equal(a.image, c.image)
    diff = a.image.astype(np.float64) - clean.image.astype(np.float64)
    for ch in range(3):
        assert diff[..., ch].std() == pytest.approx(3.0, rel=0.05)
        assert abs(diff[..., ch].mean()) < 0.05
    np.testing.assert_array_equal(diff[..., 0], diff[..., 1])  # the same on all channels
    for field in ("depth_m", "obstacle_id", "points_ned"):
        np.testing.assert_array_equal(getattr(a, field), getattr(clean, field))


def test_lambert_shading_and_gain():
    sun_up = Lighting(noise_std=0.0, ambient=0.2, sun_elevation_deg=90.0)
    half = Lighting(noise_std=0.0, ambient=0.2, sun_elevation_deg=30.0, gain=1.0)
    pose = nadir_pose(0.0, 0.0, 5.0)
    a = Renderer(world(lighting=sun_up), CAM).render(*pose).image.astype(np.float64)
    b = Renderer(world(lighting=half), CAM).render(*pose).image.astype(np.float64)
    # flat ground: shade = ambient + (1 - ambient)·sin(elevation): 1.0 vs 0.6
    assert b.mean() / a.mean() == pytest.approx(0.6, rel=0.01)


def test_result_fields_and_sky():
    sc = world([box(6.0, 0.0, 1.0, 1.0, 1.0)])
    R_fwd = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # horizon in the middle
    res = Renderer(sc, CAM).render(R_fwd, np.array([0.0, 0.0, -1.0]), noise=False)
    H, W = 240, 320
    assert res.image.shape == (H, W, 3) and res.image.dtype == np.uint8
    assert res.gray.shape == (H, W) and res.gray.dtype == np.uint8
    assert res.depth_m.dtype == np.float32 and res.height_above_ground_m.dtype == np.float32
    assert res.obstacle_id.dtype == np.int16 and res.points_ned.shape == (H, W, 3)
    sky = res.obstacle_id == -2
    assert sky[:100].all() and not sky[140:].any()
    assert np.isinf(res.depth_m[sky]).all() and np.isnan(res.points_ned[sky]).all()
    assert np.isnan(res.height_above_ground_m[sky]).all()
    np.testing.assert_array_equal(res.image[sky][0], sc.lighting.background_bgr)
    assert res.obstacle_fraction == pytest.approx((res.obstacle_id >= 0).mean())
    with pytest.raises(ValueError):
        Renderer(sc, CAM).render(np.eye(3), np.array([0.0, np.nan, -1.0]))


def test_render_time_budget():
    """320x240 over the obstacle field with obstacles in view, on one OpenCV thread.

    The budget is 15 ms. What is asserted is the CPU time of the rendering thread (so that other
    jobs on a shared machine do not count against it), with a 25 ms bound so that a slower CI
    machine does not flake; the figures are printed (pytest -s)."""
    sc = load_scenario("obstacle_field")
    r = Renderer(sc, CAM, rng=0)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        poses = [camera_pose(np.array([16.0 + 0.1 * i, 0.0, -5.0]), euler_to_R(0.03, -0.05, 0.2), CAM) for i in range(12)]
        assert r.render(*poses[0]).obstacle_fraction > 0.2
        cpu, wall = [], []
        for pose in poses:
            t0, c0 = time.perf_counter(), time.thread_time()
            r.render(*pose)
            cpu.append(time.thread_time() - c0)
            wall.append(time.perf_counter() - t0)
    finally:
        cv2.setNumThreads(threads)
    cpu_ms, wall_ms = 1e3 * float(np.median(cpu[2:])), 1e3 * float(np.median(wall[2:]))
    print(f"render median: {cpu_ms:.2f} ms CPU, {wall_ms:.2f} ms wall")
    assert cpu_ms <= 25.0


class _NoCulling(Renderer):
    """Every obstacle tested against every pixel, in scenario order, no occlusion skip."""

    def _on_screen(self, R, c):
        whole = (slice(0, self.camera.height_px), slice(0, self.camera.width_px))
        return [(sol, whole, 0.0) for sol in self._solids]


@pytest.mark.parametrize("cam", [CAM, CameraModel.from_fov(hfov_deg=70.0, dist=[-0.3, 0.1, 0.0, 0.0, 0.0])])
def test_culling_and_ordering_change_nothing(cam):
    """Screen-rectangle culling (near-plane clipped, distortion-aware), nearest-first order and the
    occlusion skip are optimisations: the frame must equal the brute-force one exactly."""
    rng = np.random.default_rng(5)
    obstacles = []
    for i in range(25):
        n, e = rng.uniform(-6, 6, 2)
        if i % 2:
            obstacles.append(box(n, e, *rng.uniform(0.3, 2.0, 2), rng.uniform(0.3, 3.0), yaw=rng.uniform(0, 90),
                                 base=rng.choice([0.0, 0.5])))
        else:
            obstacles.append(cyl(n, e, rng.uniform(0.2, 0.8), rng.uniform(0.3, 3.0)))
    obstacles.append(box(0.0, 1.5, 10.0, 0.3, 3.0))  # a wall reaching behind the camera of pose 4
    sc = world(obstacles, slope=(0.05, -0.03))
    fast, slow = Renderer(sc, cam), _NoCulling(sc, cam)
    poses = [
        camera_pose(np.array([0.0, 0.0, -1.2]), euler_to_R(0.1, 1.2, 0.4), cam),  # low, oblique, among them
        camera_pose(np.array([1.0, -2.0, -6.0]), euler_to_R(-0.1, 0.05, 2.0), cam),
        camera_pose(np.array([-3.0, 2.0, -2.0]), euler_to_R(0.0, np.pi / 2, -0.7), cam),  # forward, corners behind
        camera_pose(np.array([0.0, 0.5, -1.5]), euler_to_R(0.0, np.pi / 2 - 0.1, 0.3), cam),  # beside the wall
    ]
    for R_ned_cam, c in poses:
        a, b = fast.render(R_ned_cam, c, noise=False), slow.render(R_ned_cam, c, noise=False)
        assert (a.obstacle_id >= 0).mean() > 0.05
        np.testing.assert_array_equal(a.obstacle_id, b.obstacle_id)
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
        np.testing.assert_array_equal(a.image, b.image)


class _NoGroundShortcuts(Renderer):
    _ground_shortcuts = False


@pytest.mark.parametrize("scenario, n_poses", [("corridor", 6), ("landing_field_surfaces", 4)])
def test_ground_gathers_and_patch_culling_change_nothing(scenario, n_poses):
    """Texturing only the visible ground of a covered oblique view, and skipping patches outside the
    view, are optimisations: the frame must equal the one textured whole, patch by patch, exactly."""
    from mav_ssl.eval.surfaces import make_pairs

    cam, _, pairs = make_pairs(scenario, "test", n_poses, 3)
    sc = load_scenario(scenario)
    fast, slow = Renderer(sc, cam), _NoGroundShortcuts(sc, cam)
    covered = 0
    for p in pairs:
        a, b = fast.render(p.R_ned_cam0, p.c_ned0, noise=False), slow.render(p.R_ned_cam0, p.c_ned0, noise=False)
        covered += (a.obstacle_id == ID_GROUND).mean() < 0.8
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_array_equal(a.obstacle_id, b.obstacle_id)
    if scenario == "corridor":
        assert covered >= n_poses // 2  # the gathered path did run


def test_ground_shortcuts_change_nothing_on_magnified_ground():
    # low views over magnified texture (lods below 0, which the sampler clips to level 0) with a box
    # covering most of them: the shortcuts must change nothing here either
    sc = world([box(0.0, 0.3, 1.2, 0.8, 0.3)], slope=(0.02, 0.0))
    fast, slow = Renderer(sc, CAM), _NoGroundShortcuts(sc, CAM)
    for h, pitch in ((1.0, 0.4), (0.9, 0.3), (1.1, 0.5)):
        R, c = camera_pose(np.array([0.0, 0.0, -h]), euler_to_R(0.0, pitch, 0.3), CAM)
        a, b = fast.render(R, c, noise=False), slow.render(R, c, noise=False)
        assert (a.obstacle_id >= 0).mean() > 0.2
        np.testing.assert_array_equal(a.image, b.image)


def test_render_flight_follows_the_flight():
    from mav_ssl.sim import make_flight

    sc = world([box(2.0, 0.0, 1.0, 1.0, 1.0)], lighting=Lighting(noise_std=1.0))
    f = make_flight("lateral", height_m=4.0, speed_m_s=2.0, duration_s=0.2, fps=20, rng=0)
    frames = list(Renderer(sc, CAM, rng=3).render_flight(f))
    assert [t for t, _ in frames] == list(f.t_s)
    single = Renderer(sc, CAM, rng=3)
    for (t, res), p, R in zip(frames, f.p_ned, f.R_ned_body):
        np.testing.assert_array_equal(res.image, single.render_pose(p, R).image)


def test_sub_pixel_motion_moves_the_image_rather_than_re_blurring_it():
    """With the default mip rule, Lucas-Kanade tracks a known sub-pixel camera shift over rendered
    grass to ~0.02 px (noise-free): the renderer does not add phase jitter of its own. (With the
    sharper lod_bias=-1 the same check gives ~0.029 px: bilinear phase effects at a texel per pixel.)"""
    from mav_ssl.flow.track import CornerTracker
    from mav_ssl.sim.scenario import load_scenario

    r = Renderer(load_scenario("flat_grass"), CAM)
    errs = []
    for h in (2.0, 3.0, 3.5, 4.0, 6.0):
        a = r.render_pose(np.array([0.0, 0.0, -h]), np.eye(3), noise=False).gray
        for d_px in (0.13, 0.37, 0.5, 0.71, 1.5, 2.3):
            b = r.render_pose(np.array([0.0, d_px * h / CAM.fx, -h]), np.eye(3), noise=False).gray
            tracker = CornerTracker()
            tracker.update(a, 0.0)
            tracks = tracker.update(b, 0.1)
            assert tracks.valid
            # moving east shifts the ground west in the image (image x = east)
            errs.append(np.mean(np.abs(tracks.flow_px - [-d_px, 0.0])))
    assert np.mean(errs) < 0.024
