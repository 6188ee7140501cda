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


def _remap_level(tex: MipTexture, lvl: int, u0: np.ndarray, v0: np.ndarray) -> np.ndarray:
    """Bilinear samples of level ``lvl`` at level-0 coordinates ``u0, v0`` (2-D float32 maps).

    Returns (rows, cols, C) float32.
    """
    pw, ph = tex.periods[lvl]
    s = np.float32(1.0 / (1 << lvl))
    # Reduce to one period (floor is ~30x faster than np.mod on float32), then shift into the padding.
    u = u0 * s
    u -= np.floor(u * np.float32(1.0 / pw)) * np.float32(pw)
    u += np.float32(tex.pad)
    v = v0 * s
    v -= np.floor(v * np.float32(1.0 / ph)) * np.float32(ph)
    v += np.float32(tex.pad)
    if tex.channels == 1:
        out = cv2.remap(tex.levels[lvl], u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    else:
        # For 3 channels the fixed-point maps pay for their conversion (measured 0.55 vs 0.85 ms).
        m1, m2 = cv2.convertMaps(u, v, cv2.CV_16SC2)
        out = cv2.remap(tex.levels[lvl], m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(u.shape + (tex.channels,)).astype(np.float32)


def sample_mip(tex: MipTexture, u0: np.ndarray, v0: np.ndarray, lod: np.ndarray) -> np.ndarray:
    """Trilinear samples of a mip texture.

    Parameters
    ----------
    tex : the texture.
    u0, v0 : float32 level-0 texture coordinates (column, row), any real value (the texture tiles);
        any shape ``S`` (a 2-D map samples in place, anything else is laid out in rows of 256).
    lod : float32 level of detail of shape ``S``: ``log2`` of the pixel footprint in level-0
        texture pixels. Each sample blends the two levels nearest to it.

    Returns
    -------
    ``S + (C,)`` float32 grey levels, C = ``tex.channels``.
    """
    shape = np.shape(u0)
    n = int(np.prod(shape))
    if n == 0:
        return np.empty(shape + (tex.channels,), np.float32)
    u0 = np.asarray(u0, np.float32)
    v0 = np.asarray(v0, np.float32)
    lod = np.clip(np.asarray(lod, np.float32), 0.0, tex.n_levels - 1.0)
    if len(shape) != 2:
        # cv2.remap needs a 2-D map with < 32767 rows and columns.
        cols = 256
        rows = -(-n // cols)
        pad = rows * cols - n

        def lay(a):
            a = a.ravel()
            return np.concatenate([a, np.zeros(pad, np.float32)]).reshape(rows, cols) if pad else a.reshape(rows, cols)

        u0, v0, lod = lay(u0), lay(v0), lay(lod)
    lo_lvl = int(np.floor(lod.min()))
    hi_lvl = min(int(np.ceil(lod.max())), tex.n_levels - 1)
    out = None
    for lvl in range(lo_lvl, hi_lvl + 1):
        if lo_lvl == hi_lvl:
            w = None
        else:
            w = np.float32(1.0) - np.abs(lod - np.float32(lvl))
            np.maximum(w, 0.0, out=w)
            if not w.any():
                continue
        a = _remap_level(tex, lvl, u0, v0)
        if w is not None:
            a *= w[..., None]
        out = a if out is None else out + a
    out = out.reshape(-1, tex.channels)[:n] if len(shape) != 2 else out
    return out.reshape(shape + (tex.channels,))
