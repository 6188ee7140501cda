"""Ray-cast renderer of a scenario: a true perspective view from any 6-DoF camera pose.

Every pixel's ray (from :meth:`CameraModel.pixel_grid_rays`, so lens distortion is honoured) is
intersected with the ground plane and with each obstacle that can be on screen; the nearest hit wins
(a z-buffer by ray parameter). Obstacles are solid 3-D volumes, so moving the camera produces the
parallax that the optical-flow roughness cue measures. Surfaces are textured with mip-mapped real
photographs (see :mod:`mav_ssl.sim.textures`) and Lambert-shaded by the sun.

Besides the image the renderer returns per-pixel ground truth (depth, obstacle id, height above
ground, hit point). The vision loop never reads it; tests and evaluations do.

All per-pixel work is vectorised numpy/OpenCV, in float32 where the precision allows it
(coordinates are taken relative to the camera or the obstacle before they become float32).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from ..camera import CameraModel, Plane, camera_pose
from .scenario import Box, Cylinder, Scenario
from .textures import MipTexture, build_mip, load_texture_image, sample_mip

__all__ = ["RenderResult", "Renderer", "raycast", "ID_GROUND", "ID_NOTHING"]

#: ``obstacle_id`` of pixels showing the ground (or a ground patch).
ID_GROUND = -1
#: ``obstacle_id`` of pixels whose ray hit nothing (sky, beyond the horizon).
ID_NOTHING = -2
#: an oblique view is ground-textured only where the ground is visible when less than this
#: fraction of it is (below it the gathers cost less than texturing the hidden pixels)
_GATHER_GROUND_BELOW = 0.8

#: Ray parameters below this are "at the origin" (self-hits of a rangefinder on its own surface).
_T_MIN = 1e-4
#: Near plane (camera z, m): obstacle surface closer than this to the camera is not drawn.
_Z_NEAR = 1e-3
#: The 12 edges of a bounding box whose corners are [top ring 0-3, bottom ring 4-7].
_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])
#: How far a standing obstacle reaches below the ground at its lowest footprint corner, so that on
#: sloped ground no gap shows between the obstacle and the ground.
_SINK_M = 0.05


@dataclass(frozen=True, eq=False)
class RenderResult:
    """One rendered frame and its ground truth.

    Attributes
    ----------
    image : (H, W, 3) uint8 BGR.
    depth_m : (H, W) float32, z along the optical axis of the hit point (m); ``inf`` where nothing was hit.
    obstacle_id : (H, W) int16; ``-1`` ground or patch, ``-2`` nothing hit, ``i >= 0`` index into
        ``scenario.obstacles``.
    height_above_ground_m : (H, W) float32, altitude of the hit point minus the ground altitude at
        its north/east (0 on the ground); NaN where nothing was hit.
    points_ned : (H, W, 3) float32 hit points in local NED (m); NaN where nothing was hit.
    """

    image: np.ndarray
    depth_m: np.ndarray
    obstacle_id: np.ndarray
    height_above_ground_m: np.ndarray
    points_ned: np.ndarray

    @cached_property
    def gray(self) -> np.ndarray:
        """(H, W) uint8 grey image (OpenCV's BGR→grey weights)."""
        return cv2.cvtColor(self.image, cv2.COLOR_BGR2GRAY)

    @property
    def obstacle_fraction(self) -> float:
        """Fraction of the pixels that show an obstacle."""
        return float(np.count_nonzero(self.obstacle_id >= 0)) / self.obstacle_id.size


# -- geometry of the solids ---------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class _Solid:
    """An obstacle resolved against the ground: world altitudes instead of heights above ground."""

    index: int
    kind: str  # "box" | "cylinder"
    north_m: float
    east_m: float
    cos_yaw: float
    sin_yaw: float
    half_x_m: float  # box half sizes; for a cylinder both are the radius
    half_y_m: float
    radius_m: float
    top_alt_m: float
    bottom_alt_m: float
    texture: Path
    scale_m_px: float
    tint_bgr: np.ndarray
    corners_ned: np.ndarray  # (8, 3) corners of a bounding box, for screen culling


def _solids(scenario: Scenario) -> tuple[_Solid, ...]:
    plane = scenario.ground_plane
    out = []
    for i, ob in enumerate(scenario.obstacles):
        if isinstance(ob, Box):
            c, s = np.cos(np.radians(ob.yaw_deg)), np.sin(np.radians(ob.yaw_deg))
            hx, hy, r = ob.size_m[0] / 2.0, ob.size_m[1] / 2.0, 0.0
            kind = "box"
        elif isinstance(ob, Cylinder):
            c, s, hx, hy, r = 1.0, 0.0, ob.radius_m, ob.radius_m, ob.radius_m
            kind = "cylinder"
        else:  # pragma: no cover - the scenario parser only builds the two kinds
            raise TypeError(f"unknown obstacle type {type(ob).__name__}")
        # Footprint corners in NED (box frame x = (cos, sin), y = (-sin, cos) in north/east).
        lx = np.array([-hx, hx, hx, -hx])
        ly = np.array([-hy, -hy, hy, hy])
        cn = ob.north_m + c * lx - s * ly
        ce = ob.east_m + s * lx + c * ly
        g_centre = float(plane.altitude_at(ob.north_m, ob.east_m))
        top = g_centre + ob.height_m
        if ob.base_m > 0:
            bottom = g_centre + ob.base_m
        else:
            bottom = float(np.min(plane.altitude_at(cn, ce))) - _SINK_M
        corners = np.array(
            [[n, e, -alt] for alt in (top, bottom) for n, e in zip(cn, ce)], dtype=np.float64
        )
        out.append(
            _Solid(i, kind, ob.north_m, ob.east_m, float(c), float(s), hx, hy, r, top, bottom,
                   ob.texture, ob.scale_m_px, np.asarray(ob.tint_bgr, np.float32), corners)
        )
    return tuple(out)


def _intersect_box(sol: _Solid, oN, oE, oD, dN, dE, dD):
    """Ray–box slab test in the box's yawed frame.

    ``o*`` are origin components (scalars or arrays, NED, m), ``d*`` direction arrays. Returns the
    ray parameter ``t`` of the entry point (``inf`` on a miss, or when the origin is inside).
    A direction component of exactly zero gives ±inf slab bounds, which the min/max handle; the
    measure-zero case of an origin exactly on a face plane gives NaN, i.e. a miss.
    """
    c, s = sol.cos_yaw, sol.sin_yaw
    rn, re = oN - sol.north_m, oE - sol.east_m
    ox, oy, oz = c * rn + s * re, -s * rn + c * re, -oD  # z = altitude (up)
    with np.errstate(divide="ignore", invalid="ignore"):
        ix, iy, iz = 1.0 / (c * dN + s * dE), 1.0 / (c * dE - s * dN), -1.0 / dD
        tx1, tx2 = (-sol.half_x_m - ox) * ix, (sol.half_x_m - ox) * ix
        ty1, ty2 = (-sol.half_y_m - oy) * iy, (sol.half_y_m - oy) * iy
        tz1, tz2 = (sol.bottom_alt_m - oz) * iz, (sol.top_alt_m - oz) * iz
        tnear = np.maximum(np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2)), np.minimum(tz1, tz2))
        tfar = np.minimum(np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2)), np.maximum(tz1, tz2))
        hit = (tnear <= tfar) & (tnear > _T_MIN)
    return np.where(hit, tnear, np.inf)


def _intersect_cylinder(sol: _Solid, oN, oE, oD, dN, dE, dD):
    """Ray–cylinder: the side and the end disks. Same conventions as :func:`_intersect_box`."""
    ox, oy, oz = oN - sol.north_m, oE - sol.east_m, -oD
    r2 = sol.radius_m**2
    scalar_origin = np.ndim(oz) == 0
    with np.errstate(divide="ignore", invalid="ignore"):
        a = dN * dN + dE * dE
        b = ox * dN + oy * dE  # half of the usual b
        cc = ox * ox + oy * oy - r2
        # Entry root; a negative discriminant gives NaN and fails every comparison below (a miss).
        t = (-b - np.sqrt(b * b - a * cc)) / a
        alt = oz - t * dD
        t = np.where((t > _T_MIN) & (alt <= sol.top_alt_m) & (alt >= sol.bottom_alt_m), t, np.inf)
        # End disks: seen only from above the top (looking down) or below the bottom (looking up).
        for z_cap, sign in ((sol.top_alt_m, 1.0), (sol.bottom_alt_m, -1.0)):
            above = (oz - z_cap) * sign >= 0
            if scalar_origin and not above:
                continue
            t_cap = (oz - z_cap) / dD  # alt(t) = oz - t·dD = z_cap
            ok = (t_cap > _T_MIN) & ((ox + t_cap * dN) ** 2 + (oy + t_cap * dE) ** 2 <= r2)
            if not scalar_origin:
                ok &= above
            t = np.where(ok & (t_cap < t), t_cap, t)
    return t


def _intersect(sol: _Solid, *args):
    return (_intersect_box if sol.kind == "box" else _intersect_cylinder)(sol, *args)


def _intersect_ground(plane: Plane, oN, oE, oD, dN, dE, dD):
    """Ray parameter of the ground hit; only from above the plane, ``inf`` elsewhere."""
    n = plane.normal_ned
    h = n[0] * oN + n[1] * oE + n[2] * oD - plane.offset_m  # > 0 above the ground
    nd = n[0] * dN + n[1] * dE + n[2] * dD
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -h / nd
    return np.where((nd < -1e-12) & (h > 0) & (t > _T_MIN), t, np.inf)


def raycast(scenario: Scenario, origins_ned: np.ndarray, dirs_ned: np.ndarray):
    """Cast rays into a scenario (e.g. a rangefinder).

    Parameters
    ----------
    scenario : the world.
    origins_ned : (N, 3) or (3,) ray origins, NED, m.
    dirs_ned : (N, 3) ray directions, NED (any non-zero length; normalised here).

    Returns
    -------
    range_m : (N,) float64 distance along the unit direction to the first hit; ``inf`` if none.
    obstacle_id : (N,) int16; -1 ground, -2 nothing hit, i >= 0 obstacle index.

    :meth:`Renderer.raycast` does the same without re-resolving the obstacles on every call.
    """
    return _raycast(scenario.ground_plane, _solids(scenario), origins_ned, dirs_ned)


def _raycast(plane: Plane, solids, origins_ned, dirs_ned):
    d = np.asarray(dirs_ned, dtype=np.float64).reshape(-1, 3)
    o = np.broadcast_to(np.asarray(origins_ned, dtype=np.float64), d.shape)
    norm = np.linalg.norm(d, axis=1)
    if not (np.all(np.isfinite(norm)) and np.all(norm > 0) and np.all(np.isfinite(o))):
        raise ValueError("raycast: origins must be finite and directions finite and non-zero")
    d = d / norm[:, None]
    args = (o[:, 0], o[:, 1], o[:, 2], d[:, 0], d[:, 1], d[:, 2])
    best = _intersect_ground(plane, *args)
    ids = np.where(np.isfinite(best), ID_GROUND, ID_NOTHING).astype(np.int16)
    for sol in solids:
        t = _intersect(sol, *args)
        closer = t < best
        best = np.where(closer, t, best)
        ids[closer] = sol.index
    return best, ids


# -- the renderer ---------------------------------------------------------------------------------
class Renderer:
    """Renders a scenario through a camera model.

    Parameters
    ----------
    scenario : the world.
    camera : intrinsics, distortion and image size (its mounting is used by :meth:`render_pose`).
    rng : seed or ``numpy.random.Generator`` for the sensor noise.

    Textures are loaded (and their pyramids built) once, here, and kept per file path.
    """

    #: texture an oblique, mostly covered view's ground only where it is visible, and test ground
    #: patches only where they overlap the view (optimisations: the frame is the same without)
    _ground_shortcuts = True

    def __init__(self, scenario: Scenario, camera: CameraModel, rng=None, lod_bias: float = 0.0):
        if not np.isfinite(lod_bias) or not -2.0 <= lod_bias <= 2.0:
            raise ValueError(f"lod_bias must be in [-2, 2], got {lod_bias}")
        self.scenario = scenario
        self.lod_bias = float(lod_bias)
        self.camera = camera
        self._rng = np.random.default_rng(rng)
        rays = camera.pixel_grid_rays()  # (H, W, 3), z = 1
        self._rx = np.ascontiguousarray(rays[..., 0], dtype=np.float32)
        self._ry = np.ascontiguousarray(rays[..., 1], dtype=np.float32)
        self._ray_norm = np.sqrt(self._rx**2 + self._ry**2 + 1.0).astype(np.float32)
        # Per column/row extent of the pixels' (undistorted) normalised coordinates, for culling.
        self._col_xmin, self._col_xmax = rays[..., 0].min(0), rays[..., 0].max(0)
        self._row_ymin, self._row_ymax = rays[..., 1].min(1), rays[..., 1].max(1)
        self._monotonic_rays = all(
            np.all(np.diff(a) >= 0) for a in (self._col_xmin, self._col_xmax, self._row_ymin, self._row_ymax)
        )
        # Angular size of a pixel near the axis; the footprint formula below scales it off-axis.
        self._inv_f = np.float32(2.0 / (camera.fx + camera.fy))
        self._solids = _solids(scenario)
        self._corners = (
            np.stack([s.corners_ned for s in self._solids]) if self._solids else np.zeros((0, 8, 3))
        )
        self._table = _solid_table(self._solids)
        self._textures: dict[Path, MipTexture] = {}
        for path in [scenario.ground.texture, *[p.texture for p in scenario.patches], *[s.texture for s in self._solids]]:
            self._texture(path)
        li = scenario.lighting
        self._sun = np.asarray(li.sun_ned, dtype=np.float32)

    def _texture(self, path: Path) -> MipTexture:
        tex = self._textures.get(path)
        if tex is None:
            tex = build_mip(load_texture_image(path))
            self._textures[path] = tex
        return tex

    # -- public ------------------------------------------------------------------------------
    def render_pose(self, p_ned: np.ndarray, R_ned_body: np.ndarray, **kw) -> RenderResult:
        """Render the view of this renderer's camera on a vehicle at ``p_ned`` with attitude ``R_ned_body``."""
        R_ned_cam, c_ned = camera_pose(p_ned, R_ned_body, self.camera)
        return self.render(R_ned_cam, c_ned, **kw)

    def raycast(self, origins_ned: np.ndarray, dirs_ned: np.ndarray):
        """:func:`raycast` into this renderer's scenario: ``(range_m (N,), obstacle_id (N,))``."""
        return _raycast(self.scenario.ground_plane, self._solids, origins_ned, dirs_ned)

    def render_flight(self, flight, *, noise: bool = True):
        """Yield ``(t_s, RenderResult)`` for every frame of a :class:`mav_ssl.sim.flight.Flight`."""
        for i in range(len(flight.t_s)):
            yield float(flight.t_s[i]), self.render_pose(flight.p_ned[i], flight.R_ned_body[i], noise=noise)

    def render(self, R_ned_cam: np.ndarray, c_ned_m: np.ndarray, *, noise: bool = True) -> RenderResult:
        """Render the view from a camera at ``c_ned_m`` (NED, m) with attitude ``R_ned_cam``.

        ``noise=False`` leaves out the sensor noise (ground truth is the same either way).
        """
        R = np.asarray(R_ned_cam, dtype=np.float64)
        c = np.asarray(c_ned_m, dtype=np.float64).reshape(-1)
        if R.shape != (3, 3) or c.shape != (3,) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(c))):
            raise ValueError(f"render: need a finite 3x3 R_ned_cam and 3-vector c_ned_m, got {R.shape} and {c.shape}")
        cam = self.camera
        H, W = cam.height_px, cam.width_px
        Rf = R.astype(np.float32)
        # Ray directions in NED; camera rays are (x, y, 1), so the ray parameter t is the z-depth.
        rx, ry = self._rx, self._ry
        dN = rx * Rf[0, 0] + ry * Rf[0, 1] + Rf[0, 2]
        dE = rx * Rf[1, 0] + ry * Rf[1, 1] + Rf[1, 2]
        dD = rx * Rf[2, 0] + ry * Rf[2, 1] + Rf[2, 2]

        # Ground, with the camera as origin (coordinates relative to the camera keep float32 exact).
        plane = self.scenario.ground_plane
        n = plane.normal_ned
        h_cam = float(n @ c - plane.offset_m)  # camera's distance above the ground plane
        nd_ground = np.float32(n[0]) * dN + np.float32(n[1]) * dE + np.float32(n[2]) * dD
        if h_cam > 0:
            with np.errstate(divide="ignore"):
                depth = np.float32(-h_cam) / nd_ground
            depth[nd_ground >= np.float32(-1e-9)] = np.inf
        else:
            depth = np.full((H, W), np.inf, np.float32)
        surf = np.full((H, W), ID_GROUND, np.int16)

        # Obstacles: z-buffer over the screen rectangle each can cover, nearest first, skipping
        # any whose nearest possible depth is behind everything already in its rectangle.
        zero = np.float32(0.0)
        any_obstacle = False
        for sol, sl, z_min in self._on_screen(R, c):
            if not (depth[sl] > z_min).any():
                continue  # fully occluded
            t = _intersect(_relative(sol, c), zero, zero, zero, dN[sl], dE[sl], dD[sl])
            closer = t < depth[sl]
            if not closer.any():
                continue
            np.copyto(depth[sl], t, where=closer)
            np.copyto(surf[sl], np.int16(sol.index), where=closer)
            any_obstacle = True

        hit = depth < np.inf
        all_hit = bool(hit.all())
        t0 = depth if all_hit else np.where(hit, depth, zero)
        if not all_hit:
            surf[~hit] = ID_NOTHING
        pN, pE, pD = t0 * dN, t0 * dE, t0 * dD  # hit points relative to the camera

        # The image is built as three float32 planes (B, G, R): numpy broadcasting into an
        # interleaved last axis of 3 is an order of magnitude slower than plane-wise work.
        planes = self._shade_ground(depth, t0, nd_ground, pN, pE, c, surf if any_obstacle else None)
        if any_obstacle:
            self._shade_solids(planes, surf, depth, pN, pE, pD, dN, dE, dD, c)
        if not all_hit:
            miss = ~hit
            for pl, bg in zip(planes, self.scenario.lighting.background_bgr):
                pl[miss] = bg
        std = self.scenario.lighting.noise_std
        # Luminance noise, the same on the three channels, so the grey image has exactly noise_std
        # (and it costs one Gaussian per pixel instead of three). +0.5 rounds in the conversion.
        if noise and std > 0:
            offset = self._rng.standard_normal((H, W), dtype=np.float32) * np.float32(std) + np.float32(0.5)
        else:
            offset = np.float32(0.5)
        for pl in planes:
            pl += offset
            np.clip(pl, 0.0, 255.0, out=pl)
        image = cv2.merge([pl.astype(np.uint8) for pl in planes])

        # Height above ground = hit altitude − ground altitude at the hit's north/east, evaluated
        # relative to the camera so that float32 keeps millimetres far from the origin.
        slope_n, slope_e = n[0] / n[2], n[1] / n[2]  # ground altitude rise per m north / east
        cam_hag = float(-c[2] - plane.altitude_at(c[0], c[1]))
        hag = np.float32(cam_hag) - pD - np.float32(slope_n) * pN - np.float32(slope_e) * pE
        points = cv2.merge([pN + np.float32(c[0]), pE + np.float32(c[1]), pD + np.float32(c[2])])
        if not all_hit:
            hag[~hit] = np.nan
            points[~hit] = np.nan
        return RenderResult(image=image, depth_m=depth, obstacle_id=surf, height_above_ground_m=hag, points_ned=points)

    # -- internals ---------------------------------------------------------------------------
    def _on_screen(self, R: np.ndarray, c: np.ndarray):
        """Obstacles that can be in view: ``(solid, (row slice, column slice), z_min)``, nearest first.

        Each bounding box is clipped by the near plane z = ``_Z_NEAR`` (its corners in front plus
        the points where its 12 edges cross the plane), and those points are projected with the
        pinhole model into undistorted normalised coordinates: the projection of the visible part
        of a convex solid lies in their hull. The pixel rectangle is read off the per-row/column
        extent of the pixels' own undistorted rays, so lens distortion is handled exactly.
        """
        if not self._solids:
            return []
        P = (self._corners - c) @ R  # (n, 8, 3) camera frame
        z = P[..., 2]
        A, B = P[:, _EDGES[:, 0]], P[:, _EDGES[:, 1]]  # (n, 12, 3)
        za, zb = A[..., 2], B[..., 2]
        crosses = (za - _Z_NEAR) * (zb - _Z_NEAR) < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(crosses, (_Z_NEAR - za) / (zb - za), 0.0)
        Q = A + s[..., None] * (B - A)
        pts = np.concatenate([P, Q], axis=1)  # (n, 20, 3)
        valid = np.concatenate([z > _Z_NEAR, crosses], axis=1)
        zz = np.where(valid, pts[..., 2], 1.0)
        x, y = pts[..., 0] / zz, pts[..., 1] / zz
        margin = 2.0 * float(self._inv_f)  # two pixels
        xmin = np.where(valid, x, np.inf).min(1) - margin
        xmax = np.where(valid, x, -np.inf).max(1) + margin
        ymin = np.where(valid, y, np.inf).min(1) - margin
        ymax = np.where(valid, y, -np.inf).max(1) + margin
        overlaps = valid.any(1)
        overlaps &= (xmax >= self._col_xmin[0]) & (xmin <= self._col_xmax[-1])
        overlaps &= (ymax >= self._row_ymin[0]) & (ymin <= self._row_ymax[-1])
        # The depth (camera z) of a convex solid's nearest point is at least that of its nearest
        # bounding-box corner, since z is linear: a bound for the occlusion test and the order.
        z_min = np.maximum(z.min(1), _Z_NEAR)
        ks = np.flatnonzero(overlaps)
        if self._monotonic_rays:
            # first column whose rays reach xmin, last whose rays start before xmax (all at once)
            c0 = np.searchsorted(self._col_xmax, xmin[ks], "left")
            c1 = np.searchsorted(self._col_xmin, xmax[ks], "right")
            r0 = np.searchsorted(self._row_ymax, ymin[ks], "left")
            r1 = np.searchsorted(self._row_ymin, ymax[ks], "right")
        else:  # a lens so distorted that ray extents are not monotonic in the pixel index
            c0, c1, r0, r1 = (np.zeros(len(ks), int) for _ in range(4))
            for i, k in enumerate(ks):
                cols = np.flatnonzero((self._col_xmax >= xmin[k]) & (self._col_xmin <= xmax[k]))
                rows = np.flatnonzero((self._row_ymax >= ymin[k]) & (self._row_ymin <= ymax[k]))
                if cols.size and rows.size:
                    c0[i], c1[i], r0[i], r1[i] = cols[0], cols[-1] + 1, rows[0], rows[-1] + 1
        out = [
            (self._solids[k], (slice(int(a), int(b)), slice(int(cl), int(cr))), float(z_min[k]))
            for k, a, b, cl, cr in zip(ks, r0, r1, c0, c1)
            if b > a and cr > cl
        ]
        out.sort(key=lambda item: item[2])
        return out

    def _lod(self, depth, nd_abs, norm, inv_scale):
        """Mip level for each pixel: log2 of its footprint in texture pixels, minus one.

        A pixel spans about ``1/(f·|d|)`` rad across its ray ``d = (x, y, 1)``; at range ``t·|d|`` and
        incidence cos ``|n·d|/|d|`` on the surface that is ``t·|d| / (f·|n·d|)`` metres along the
        stretched direction (the larger of the two footprint axes, as GPUs choose it).
        ``lod_bias`` shifts the level. 0 (default) is the standard rule: slightly softer than a
        box-filter pixel, as a real lens and demosaicing make it, and steady under sub-pixel
        motion — the image moves rather than re-blurs, which Lucas-Kanade relies on (the flat-
        ground roughness floor is 0.044-0.054 px/frame at 2-10 m with 0, 0.05-0.08 with −1).
        −1: a ``cv2.pyrDown`` level (5-tap Gaussian) is about as smooth as a box twice its texel
        size, so one level finer is what an ideal box-filter sensor pixel sees (correlation with
        the area average 0.99 with −1, 0.86-0.89 with 0; point sampling 0.65-0.9), at the price
        of bilinear phase effects between frames at about one texel per pixel.
        """
        fp = depth * norm
        fp *= self._inv_f * inv_scale
        fp /= np.maximum(nd_abs, np.float32(1e-6))
        np.maximum(fp, np.float32(1e-6), out=fp)
        # cv2.log is ~4x faster than np.log2 here; it wants a 2-D view.
        flat2d = fp.reshape(fp.shape[0], -1) if fp.ndim != 1 else fp.reshape(-1, 1)
        lod = cv2.log(flat2d).reshape(fp.shape) * np.float32(1.0 / np.log(2.0))
        lod += np.float32(self.lod_bias)
        return lod

    def _shade(self, normal_dot_sun):
        li = self.scenario.lighting
        return np.float32(li.gain) * (
            np.float32(li.ambient) + np.float32(1.0 - li.ambient) * np.maximum(normal_dot_sun, np.float32(0.0))
        )

    def _shade_ground(self, depth, t0, nd_ground, pN, pE, c, surf=None) -> list[np.ndarray]:
        """B, G, R float32 planes of the ground (and its patches) wherever it can be seen.

        A view that is mostly ground is textured whole (no gathers); obstacle and background pixels
        are overwritten afterwards. An oblique view with much of it covered (walls, furniture) is
        textured only where ``surf`` says the ground is visible: its samples go through the
        sparse, per-sample path either way, so the visible pixels are the same and the rest are
        not computed. Patches are tested only where they can overlap the view's footprint.
        """
        sc = self.scenario
        shade = float(self._shade(np.float32(sc.ground_plane.normal_ned @ self._sun)))
        # Texture column = east / scale, row = -north / scale; the camera's own (large) coordinate
        # goes in as a float64 offset, the per-pixel part relative to it stays small in float32.
        g = sc.ground
        inv = 1.0 / g.scale_m_px
        lod = self._lod(t0, np.abs(nd_ground), self._ray_norm, np.float32(inv))
        finite = depth < np.inf
        tex = self._texture(g.texture)
        sub = None
        if self._ground_shortcuts and surf is not None:
            # the whole-frame path samples per sample too only where sample_mip would: lods (clipped
            # as it clips them) spanning more than three levels
            top = np.float32(tex.n_levels - 1)
            lo, hi = np.clip(lod.min(), 0.0, top), np.clip(lod.max(), 0.0, top)
            if np.ceil(hi) - np.floor(lo) > 2:
                visible = surf == ID_GROUND
                if np.count_nonzero(visible) < _GATHER_GROUND_BELOW * visible.size:
                    sub = np.flatnonzero(visible)
        if sub is None:
            planes = sample_mip(tex, pE * np.float32(inv), pN * np.float32(-inv), lod, c[1] * inv, -c[0] * inv)
            out = _tinted(planes, shade, g.tint_bgr)
        else:
            vals = sample_mip(
                tex, pE.ravel()[sub] * np.float32(inv), pN.ravel()[sub] * np.float32(-inv), lod.ravel()[sub], c[1] * inv, -c[0] * inv
            )
            out = [np.zeros(depth.shape, np.float32) for _ in range(3)]
            for o, col in zip(out, _tinted(vals, shade, g.tint_bgr)):
                o.ravel()[sub] = col
        if not sc.patches:
            return out
        gN, gE = pN + np.float32(c[0]), pE + np.float32(c[1])
        if sub is not None:
            finite = finite & visible
        n_lo, n_hi, e_lo, e_hi = -np.inf, np.inf, -np.inf, np.inf
        if self._ground_shortcuts:
            if not finite.any():
                return out
            n_lo, n_hi = float(np.min(gN, where=finite, initial=np.inf)), float(np.max(gN, where=finite, initial=-np.inf))
            e_lo, e_hi = float(np.min(gE, where=finite, initial=np.inf)), float(np.max(gE, where=finite, initial=-np.inf))
        for p in sc.patches:
            if p.north_m[0] > n_hi or p.north_m[1] < n_lo or p.east_m[0] > e_hi or p.east_m[1] < e_lo:
                continue  # nowhere in view
            inside = (gN >= p.north_m[0]) & (gN <= p.north_m[1]) & (gE >= p.east_m[0]) & (gE <= p.east_m[1])
            inside &= finite
            flat = np.flatnonzero(inside)
            if flat.size == 0:
                continue
            pinv = 1.0 / p.scale_m_px
            lod_p = lod.ravel()[flat] + np.float32(np.log2(pinv / inv))
            cols = sample_mip(
                self._texture(p.texture), pE.ravel()[flat] * np.float32(pinv), pN.ravel()[flat] * np.float32(-pinv),
                lod_p, c[1] * pinv, -c[0] * pinv,
            )
            for o, col in zip(out, _tinted(cols, shade, p.tint_bgr)):
                o.ravel()[flat] = col
        return out

    def _shade_solids(self, planes, surf, depth, pN, pE, pD, dN, dE, dD, c):
        """Texture and shade every obstacle pixel into the B, G, R planes, in one vectorised pass.

        Per-pixel obstacle parameters come from a table indexed by obstacle id; which face was hit
        is read off the hit point (the nearest face plane), which is cheaper than tracking faces
        through the z-buffer pass. Selections are arithmetic blends (x + m·(y − x)), not np.where:
        with random masks that is several times faster. Texture look-ups are grouped per file.
        """
        flat = np.flatnonzero(surf.ravel() >= 0)
        ids = surf.ravel()[flat]
        tb = self._table
        take = lambda a: a.ravel().take(flat)  # noqa: E731
        if ids.min() == ids.max():  # one obstacle: its parameters are scalars (much faster)
            col_of = lambda a: a[ids[0]]  # noqa: E731
        else:
            col_of = lambda a: a.take(ids)  # noqa: E731
        cosy, siny, hx, hy = col_of(tb["cos"]), col_of(tb["sin"]), col_of(tb["hx"]), col_of(tb["hy"])
        top, bottom, cyl = col_of(tb["top"]), col_of(tb["bottom"]), col_of(tb["cyl"])
        north, east = col_of(tb["north"]), col_of(tb["east"])
        # Hit point relative to the footprint centre (N, E), and altitude (up).
        hN = take(pN) + (np.float32(c[0]) - north)
        hE = take(pE) + (np.float32(c[1]) - east)
        alt = -take(pD) - np.float32(c[2])
        d_cap = np.minimum(np.abs(alt - top), np.abs(alt - bottom))
        # Box-frame coordinates and distances to the side planes; for a cylinder the radial one.
        x, y = cosy * hN + siny * hE, cosy * hE - siny * hN
        rho = np.sqrt(hN * hN + hE * hE)
        ax, ay = np.abs(x), np.abs(y)
        d_x = np.abs(ax - hx)
        d_x += cyl * (np.abs(rho - hx) - d_x)
        d_y = np.abs(ay - hy) + cyl * np.float32(1e30)
        # Faces: side along ±x (cylinder: the side), side along ±y, cap (top or bottom).
        cap = ((d_cap < d_x) & (d_cap < d_y)).astype(np.float32)
        on_y = ((d_y <= d_x) & (d_y <= d_cap)).astype(np.float32)
        on_x = np.float32(1.0) - cap - on_y
        sgn_x, sgn_y = np.sign(x), np.sign(y)
        inv_rho = np.float32(1.0) / np.maximum(rho, np.float32(1e-6))
        # Normals: box ±x axis = ±(cos, sin), ±y axis = ±(-sin, cos) in north/east; cylinder radial;
        # caps up (top) or down (bottom).
        xN = sgn_x * cosy
        xN += cyl * (hN * inv_rho - xN)
        xE = sgn_x * siny
        xE += cyl * (hE * inv_rho - xE)
        nN = on_x * xN - on_y * sgn_y * siny
        nE = on_x * xE + on_y * sgn_y * cosy
        nD = cap * np.sign(alt - (top + bottom) * np.float32(0.5)) * np.float32(-1.0)
        # Side texture column: along-perimeter coordinate, continuous around a box's corners
        # (-y face s = x + hx, then +x, +y, -x faces); r·angle around a cylinder.
        sx, sy = 2 * hx, 2 * hy
        neg_y, pos_x = (sgn_y < 0).astype(np.float32), (sgn_x > 0).astype(np.float32)
        s_y = sx + sy + (hx - x)
        s_y += neg_y * ((x + hx) - s_y)
        s_x = 2 * sx + sy + (hy - y)
        s_x += pos_x * ((sx + (y + hy)) - s_x)
        u_side = s_y + on_x * (s_x - s_y)
        angle = cv2.phase(hN.reshape(-1, 1), hE.reshape(-1, 1)).reshape(-1)  # atan2(E, N) in [0, 2π)
        u_side += cyl * (hx * angle - u_side)
        # Caps use world north/east like the ground (a roof reads as a map); side rows run down
        # from the top.
        inv = col_of(tb["inv_scale"])
        u = (u_side + cap * ((hE + east) - u_side)) * inv
        v_side = top - alt
        v = (v_side + cap * (-(hN + north) - v_side)) * inv
        nd = np.abs(nN * take(dN) + nE * take(dE) + nD * take(dD))
        lod = self._lod(take(depth), nd, take(self._ray_norm), inv)
        shade = self._shade(nN * self._sun[0] + nE * self._sun[1] + nD * self._sun[2])
        tex_id = tb["tex"].take(ids)
        present = np.flatnonzero(np.bincount(tex_id, minlength=len(tb["tex_paths"])))
        for k in present:
            sel = slice(None) if len(present) == 1 else np.flatnonzero(tex_id == k)
            cols = sample_mip(self._texture(tb["tex_paths"][k]), u[sel], v[sel], lod[sel])
            fl, ii, sh = flat[sel], ids[sel], shade[sel]
            for ch in range(3):
                gain = sh * (col_of(tb["tint_planes"][ch]) if len(present) == 1 else tb["tint_planes"][ch].take(ii))
                planes[ch].ravel()[fl] = cols[min(ch, len(cols) - 1)] * gain


def _tinted(planes: list[np.ndarray], shade: float, tint_bgr) -> list[np.ndarray]:
    """B, G, R planes = texture planes (one grey plane is replicated) × shade × tint."""
    return [planes[min(k, len(planes) - 1)] * np.float32(shade * tint_bgr[k]) for k in range(3)]


def _solid_table(solids) -> dict:
    """Per-obstacle parameters as float32 arrays indexed by obstacle id (for vectorised shading)."""
    paths = sorted({s.texture for s in solids})
    f32 = lambda vals: np.asarray(vals, np.float32)  # noqa: E731
    return dict(
        north=f32([s.north_m for s in solids]),
        east=f32([s.east_m for s in solids]),
        cos=f32([s.cos_yaw for s in solids]),
        sin=f32([s.sin_yaw for s in solids]),
        hx=f32([s.half_x_m for s in solids]),
        hy=f32([s.half_y_m for s in solids]),
        top=f32([s.top_alt_m for s in solids]),
        bottom=f32([s.bottom_alt_m for s in solids]),
        cyl=np.asarray([s.kind == "cylinder" for s in solids], bool),
        inv_scale=f32([1.0 / s.scale_m_px for s in solids]),
        tint_planes=[f32([s.tint_bgr[ch] for s in solids]) for ch in range(3)],
        tex=np.asarray([paths.index(s.texture) for s in solids], np.int32),
        tex_paths=paths,
    )


def _relative(sol: _Solid, c: np.ndarray) -> _Solid:
    """The solid in coordinates relative to the camera centre ``c`` (so float32 stays precise)."""
    return _Solid(
        sol.index, sol.kind, sol.north_m - float(c[0]), sol.east_m - float(c[1]), sol.cos_yaw, sol.sin_yaw,
        sol.half_x_m, sol.half_y_m, sol.radius_m, sol.top_alt_m + float(c[2]), sol.bottom_alt_m + float(c[2]),
        sol.texture, sol.scale_m_px, sol.tint_bgr, sol.corners_ned,
    )
