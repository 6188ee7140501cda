"""Textures for the renderer: load a photograph, build a mip pyramid, sample it without aliasing.

A surface seen from far away covers many texture pixels per image pixel. Point-sampling it then
aliases: the image changes wildly between frames, Lucas-Kanade tracks garbage and the planar fit
reports a fake "roughness". So each texture is a Gaussian pyramid (``cv2.pyrDown``) and every image
pixel samples the level matching its footprint, blending the two nearest levels (trilinear mip
mapping). Textures tile by mirroring, which is seamless for any photograph.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

__all__ = ["MipTexture", "load_texture_image", "build_mip", "sample_mip"]

#: Levels below the full-resolution one; 6 levels of 2x = footprints up to 64 texture pixels.
N_COARSE_LEVELS = 6
#: Texture sides are cropped to a multiple of this so every level of the mirrored tile has an
#: integer period (2·W / 2^l) and tiling stays seamless at every level.
_SIDE_MULTIPLE = 2 ** (N_COARSE_LEVELS - 1)
#: Wrap padding kept around each level so that bilinear sampling never needs a border mode.
_PAD = 2


@dataclass(frozen=True, eq=False)
class MipTexture:
    """A mirror-tiled texture pyramid.

    ``levels[l]`` is the (2H/2^l + 2·pad, 2W/2^l + 2·pad, C) uint8 tile at level ``l``, with ``C``
    = 1 for grey photographs and 3 (BGR) for colour ones, wrap-padded by ``pad`` pixels. Level-0
    texture coordinates (column u, row v, pixel centres at integers) map to level ``l`` as
    ``u / 2^l`` (``cv2.pyrDown`` puts level-l pixel i at level-0 pixel 2i).
    """

    levels: tuple[np.ndarray, ...]
    periods: tuple[tuple[int, int], ...]  # (width, height) of the tile at each level
    channels: int
    pad: int = _PAD

    @property
    def n_levels(self) -> int:
        return len(self.levels)


def load_texture_image(path: str | Path) -> np.ndarray:
    """Read a photograph as uint8: (H, W) for grey files, (H, W, 3) BGR for colour ones."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileNotFoundError(f"cannot read texture image {path}")
    if img.dtype != np.uint8:
        raise ValueError(f"texture {path}: expected 8-bit image, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.ndim == 3 and img.shape[2] == 3 and np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(
        img[..., 1], img[..., 2]
    ):
        img = img[..., 0]  # a grey photograph saved as colour: sampling one channel is 2.5x faster
    if img.ndim not in (2, 3):
        raise ValueError(f"texture {path}: unsupported shape {img.shape}")
    return img


def build_mip(img: np.ndarray) -> MipTexture:
    """Mirror-tiled Gaussian pyramid of a uint8 (H, W) or (H, W, 3) image."""
    h = (img.shape[0] // _SIDE_MULTIPLE) * _SIDE_MULTIPLE
    w = (img.shape[1] // _SIDE_MULTIPLE) * _SIDE_MULTIPLE
    if h < _SIDE_MULTIPLE * 2 or w < _SIDE_MULTIPLE * 2:
        raise ValueError(f"texture too small: {img.shape[:2]}, need at least {2 * _SIDE_MULTIPLE} px per side")
    # Crop the centre (the photograph's edges are as good as its middle; we lose < 32 px).
    y0, x0 = (img.shape[0] - h) // 2, (img.shape[1] - w) // 2
    img = np.ascontiguousarray(img[y0 : y0 + h, x0 : x0 + w])
    # Mirror tile: [T, fliplr T; flipud T, flip T] is periodic with period (2H, 2W) and continuous.
    top = np.concatenate([img, img[:, ::-1]], axis=1)
    tile = np.ascontiguousarray(np.concatenate([top, top[::-1]], axis=0))
    levels, periods = [], []
    for lvl in range(N_COARSE_LEVELS + 1):
        if lvl > 0:
            # pyrDown of the periodic tile: pad by wrap (even amount keeps the 2i sampling grid),
            # then crop, so the coarse tile is exactly the downsampled infinite tiling.
            p = 4
            big = cv2.copyMakeBorder(tile, p, p, p, p, cv2.BORDER_WRAP)
            tile = np.ascontiguousarray(cv2.pyrDown(big)[p // 2 : -p // 2, p // 2 : -p // 2])
        periods.append((tile.shape[1], tile.shape[0]))
        levels.append(cv2.copyMakeBorder(tile, _PAD, _PAD, _PAD, _PAD, cv2.BORDER_WRAP))
    channels = 1 if img.ndim == 2 else img.shape[2]
    return MipTexture(tuple(levels), tuple(periods), channels)


def _remap_level(tex: MipTexture, lvl: int, u: np.ndarray, v: np.ndarray) -> list[np.ndarray]:
    """Bilinear samples of level ``lvl`` at level-0 coordinates ``u, v`` already reduced to the
    level-0 tile, [0, W0) × [0, H0); returns ``C`` float32 planes shaped like ``u``.

    Every level's period is the level-0 period / 2^l exactly (see :func:`build_mip`), so one
    reduction at level 0 serves all levels.
    """
    s = np.float32(1.0 / (1 << lvl))
    mu = u * s
    mu += np.float32(tex.pad)
    mv = v * s
    mv += np.float32(tex.pad)
    if tex.channels == 1:
        out = cv2.remap(tex.levels[lvl], mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return [out.astype(np.float32)]
    # For 3 channels the fixed-point maps pay for their conversion (measured 0.55 vs 0.85 ms).
    m1, m2 = cv2.convertMaps(mu, mv, cv2.CV_16SC2)
    out = cv2.remap(tex.levels[lvl], m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    # Split before converting: numpy converts interleaved (H, W, 3) uint8 ~15x slower than planes.
    return [p.astype(np.float32) for p in cv2.split(out)]


def _reduce(rel: np.ndarray, off: float, period: int) -> np.ndarray:
    """``rel + off`` reduced to [0, period): the offset in float64, per pixel only if needed."""
    m = rel + np.float32(off % period)
    if float(m.min()) < 0.0 or float(m.max()) >= period:
        # floor is ~30x faster than np.mod on float32
        m -= np.floor(m * np.float32(1.0 / period)) * np.float32(period)
        # float32 rounding can land exactly on the period
        m[m >= np.float32(period)] = 0.0
    return m


def sample_mip(tex: MipTexture, u_rel, v_rel, lod, u_off: float = 0.0, v_off: float = 0.0) -> list[np.ndarray]:
    """Trilinear samples of a mip texture, as ``C`` planes (grey: one, BGR: three).

    Parameters
    ----------
    tex : the texture.
    u_rel, v_rel : float32 level-0 texture coordinates (column, row) minus ``u_off, v_off``; any
        real value (the texture tiles). Any shape ``S``: a 2-D map spanning few levels is sampled
        in place, anything else is looked up by level groups.
    lod : float32 level of detail of shape ``S``: ``log2`` of the pixel footprint in level-0
        texture pixels. Each sample blends the two levels nearest to it.
    u_off, v_off : float64 offsets added to the coordinates (keeps float32 coordinates small).

    Returns
    -------
    list of ``C`` float32 arrays of shape ``S``, grey levels.
    """
    shape = np.shape(u_rel)
    u_rel = np.asarray(u_rel, np.float32)
    v_rel = np.asarray(v_rel, np.float32)
    lod = np.clip(np.asarray(lod, np.float32), 0.0, tex.n_levels - 1.0)
    if u_rel.size == 0:
        return [np.empty(shape, np.float32) for _ in range(tex.channels)]
    pw, ph = tex.periods[0]
    u = _reduce(u_rel, u_off, pw)
    v = _reduce(v_rel, v_off, ph)
    if len(shape) == 2 and np.ceil(lod.max()) - np.floor(lod.min()) <= 2:
        # A map whose levels of detail span at most three levels (a downward view): remap whole
        # levels, no gathers. Wider spans (oblique views) would remap every level for every pixel.
        return _sample_dense(tex, u, v, lod)
    planes = _sample_sparse(tex, u.ravel(), v.ravel(), lod.ravel())
    return [p.reshape(shape) for p in planes]


def _sample_dense(tex: MipTexture, u, v, lod) -> list[np.ndarray]:
    """Whole 2-D maps: remap every level the lods span, weighted (no gathers; 2-3 levels typically)."""
    lo_lvl = int(np.floor(lod.min()))
    hi_lvl = min(int(np.ceil(lod.max())), tex.n_levels - 1)
    if lo_lvl == hi_lvl:
        return _remap_level(tex, lo_lvl, u, v)
    out = None
    for lvl in range(lo_lvl, hi_lvl + 1):
        w = np.float32(1.0) - np.abs(lod - np.float32(lvl))
        np.maximum(w, 0.0, out=w)
        planes = _remap_level(tex, lvl, u, v)
        if out is None:
            out = [p * w for p in planes]
        else:
            for o, p in zip(out, planes):
                o += p * w
    return out


def _lay(a: np.ndarray, rows: int, cols: int) -> np.ndarray:
    pad = rows * cols - a.size
    return (np.concatenate([a, np.zeros(pad, a.dtype)]) if pad else a).reshape(rows, cols)


def _sample_sparse(tex: MipTexture, u, v, lod) -> list[np.ndarray]:
    """(N,) samples: grouped by level pair, so each sample is looked up in exactly two levels.

    The samples are ordered by level once (a stable radix sort on uint8 is O(N)), each level's
    contiguous run is laid out as a (rows, 256) map (cv2.remap needs < 32767 rows and columns),
    and the results are put back in the original order once.
    """
    n = u.size
    top = tex.n_levels - 1
    base = np.minimum(lod, np.float32(max(top - 1, 0))).astype(np.uint8)
    counts = np.bincount(base, minlength=tex.n_levels)
    if np.count_nonzero(counts) > 1:
        order = np.argsort(base, kind="stable")
        u, v, lod, base = u[order], v[order], lod[order], base[order]
    else:
        order = None
    frac = lod - base
    out = [np.empty(n, np.float32) for _ in range(tex.channels)]
    start = 0
    for lvl in np.flatnonzero(counts):
        m = int(counts[lvl])
        sl = slice(start, start + m)
        start += m
        cols = min(256, m)
        rows = -(-m // cols)
        uu, vv, ff = _lay(u[sl], rows, cols), _lay(v[sl], rows, cols), frac[sl]
        a = [p.ravel()[:m] for p in _remap_level(tex, int(lvl), uu, vv)]
        if top > 0 and ff.max() > 0:
            b = [p.ravel()[:m] for p in _remap_level(tex, int(lvl) + 1, uu, vv)]
            for pa, pb in zip(a, b):
                pa += ff * (pb - pa)
        for o, pa in zip(out, a):
            o[sl] = pa
    if order is not None:
        for k, o in enumerate(out):
            back = np.empty_like(o)
            back[order] = o
            out[k] = back
    return out
