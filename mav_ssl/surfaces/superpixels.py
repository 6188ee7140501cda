"""Superpixels (Felzenszwalb–Huttenlocher graph segmentation) and their region adjacency graph.

The segmentation is scikit-image's ``felzenszwalb`` (Cython), the reference implementation of
EGBIS [Felzenszwalb & Huttenlocher 2004] that the paper uses (Low & Manzanera 2010, §IV-A). At
320×240 it takes ~77 ms on one core, more than the whole classifier may spend, so by default it runs
on the image halved (~15 ms) and the labels are brought back to full resolution by nearest
upsampling followed by one boundary pass that re-assigns every pixel on a label boundary to the
adjacent region whose mean colour is nearest (``refine_boundaries``): boundaries are then placed to
the pixel again, which matters because the evaluation counts pixels.

The region adjacency graph lists every pair of 4-adjacent regions once (``i < j``) with the pixel
pairs on their shared boundary (``boundary_px``, grouped per edge as a CSR array), from which the
MRF's edge strengths u_ij (paper eq. 8) are averaged.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Superpixels", "RegionGraph", "segment", "region_graph", "refine_boundaries", "relabel_compact"]


@dataclass(frozen=True, eq=False)
class Superpixels:
    """An over-segmentation of one image.

    Attributes
    ----------
    labels : (H, W) int32, region index of every pixel, 0 .. n-1, every index used.
    n : number of regions.
    sizes : (n,) int64, pixel count of every region.
    """

    labels: np.ndarray
    n: int
    sizes: np.ndarray


@dataclass(frozen=True, eq=False)
class RegionGraph:
    """Region adjacency graph of a label image (4-connectivity).

    Attributes
    ----------
    n : number of nodes (regions).
    edges : (m, 2) int32, node pairs with ``edges[:, 0] < edges[:, 1]``, sorted, unique.
    boundary_count : (m,) int64, number of 4-adjacent pixel pairs shared by the two regions.
    boundary_ptr : (m + 1,) int64, pairs of edge ``e`` are ``boundary_px[boundary_ptr[e]:boundary_ptr[e+1]]``.
    boundary_px : (K, 2) int64, flat pixel indices (row * W + col) of the two pixels of each pair,
        first column in region ``edges[e, 0]``.
    """

    n: int
    edges: np.ndarray
    boundary_count: np.ndarray
    boundary_ptr: np.ndarray
    boundary_px: np.ndarray

    def boundary_mean(self, values_hw: np.ndarray) -> np.ndarray:
        """(m,) mean of an (H, W) map over each edge's boundary pixels (both sides of every pair).

        This is u_ij of the paper's eq. 8 when ``values_hw`` is the Sobel gradient magnitude.
        """
        v = np.asarray(values_hw, dtype=np.float64).ravel()
        if len(self.boundary_px) and self.boundary_px.max() >= v.size:
            raise ValueError(f"values_hw has {v.size} pixels, the graph refers to pixel {self.boundary_px.max()}")
        pair_val = 0.5 * (v[self.boundary_px[:, 0]] + v[self.boundary_px[:, 1]])
        edge_of_pair = np.repeat(np.arange(len(self.edges)), self.boundary_count)
        sums = np.bincount(edge_of_pair, weights=pair_val, minlength=len(self.edges))
        return sums / np.maximum(self.boundary_count, 1)

    def adjacency(self, weights: np.ndarray | None = None):
        """Symmetric (n, n) scipy CSR matrix with ``weights`` (default 1) on every edge."""
        import scipy.sparse as sp

        w = np.ones(len(self.edges)) if weights is None else np.asarray(weights, dtype=np.float64)
        i, j = self.edges[:, 0], self.edges[:, 1]
        return sp.csr_array((np.concatenate([w, w]), (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(self.n, self.n))


def relabel_compact(labels: np.ndarray) -> tuple[np.ndarray, int, np.ndarray]:
    """Renumber a non-negative label image to 0..n-1 in order of first label value; returns (labels, n, sizes)."""
    lab = np.asarray(labels)
    counts = np.bincount(lab.ravel())
    present = counts > 0
    remap = np.cumsum(present) - 1
    out = remap[lab].astype(np.int32)
    return out, int(present.sum()), counts[present].astype(np.int64)


def refine_boundaries(labels: np.ndarray, image: np.ndarray, n_iter: int = 1) -> np.ndarray:
    """Re-assign each pixel on a label boundary to the 4-neighbour region of nearest mean colour.

    Parameters
    ----------
    labels : (H, W) int, region labels (e.g. upsampled from a coarser segmentation).
    image : (H, W) or (H, W, C) image the regions' mean colours are taken from.
    n_iter : number of passes.

    Returns
    -------
    (H, W) int32 labels; region means are recomputed before every pass.
    """
    lab = np.asarray(labels, dtype=np.int32).copy()
    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 2:
        img = img[..., None]
    if img.shape[:2] != lab.shape:
        raise ValueError(f"image {img.shape[:2]} and labels {lab.shape} differ in size")
    H, W = lab.shape
    C = img.shape[2]
    chans = [np.ascontiguousarray(img[..., ch]).ravel() for ch in range(C)]
    for _ in range(n_iter):
        n = int(lab.max()) + 1
        flat = lab.ravel()
        # pixels with a 4-neighbour of another label
        dh = lab[:, 1:] != lab[:, :-1]
        dv = lab[1:, :] != lab[:-1, :]
        bd = np.zeros((H, W), bool)
        bd[:, 1:] |= dh
        bd[:, :-1] |= dh
        bd[1:, :] |= dv
        bd[:-1, :] |= dv
        idx = np.flatnonzero(bd)
        if idx.size == 0:
            break
        cnt = np.maximum(np.bincount(flat, minlength=n), 1).astype(np.float64)
        means = [(np.bincount(flat, weights=ch, minlength=n) / cnt).astype(np.float32) for ch in chans]
        r, col = np.divmod(idx, W)
        nb = np.stack(
            [
                idx,
                np.where(r > 0, idx - W, idx),
                np.where(r < H - 1, idx + W, idx),
                np.where(col > 0, idx - 1, idx),
                np.where(col < W - 1, idx + 1, idx),
            ],
            1,
        )
        c = flat.take(nb)
        d = np.zeros(c.shape, np.float32)
        for m, ch in zip(means, chans):  # per channel: ~5x faster than one (K, 5, C) broadcast
            diff = m.take(c)
            diff -= ch.take(idx)[:, None]
            diff *= diff
            d += diff
        best = np.take_along_axis(c, np.argmin(d, axis=1)[:, None], 1)[:, 0]
        flat = flat.copy()
        flat[idx] = best
        lab = flat.reshape(H, W)
    return lab


def segment(
    image: np.ndarray,
    scale: float = 100.0,
    sigma: float = 0.5,
    min_size_px: int = 40,
    downsample: int = 2,
) -> Superpixels:
    """Felzenszwalb–Huttenlocher superpixels of an image.

    Parameters
    ----------
    image : (H, W, 3) uint8 BGR or (H, W) uint8 gray.
    scale : EGBIS's k (observation scale, in the units of the colour differences at the segmented
        resolution); larger → fewer, larger regions.
    sigma : Gaussian pre-smoothing (pixels at the segmented resolution).
    min_size_px : minimum region size in full-resolution pixels.
    downsample : integer factor the image is reduced by before segmenting (1 = full resolution);
        labels are upsampled and their boundaries refined on the full-resolution colours.

    Returns
    -------
    Superpixels
    """
    from skimage.segmentation import felzenszwalb

    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise ValueError(f"image must be HxW or HxWx3 uint8, got {img.shape} {img.dtype}")
    if not (isinstance(downsample, (int, np.integer)) and downsample >= 1):
        raise ValueError(f"downsample must be an integer >= 1, got {downsample!r}")
    H, W = img.shape[:2]
    if downsample > 1:
        small = cv2.resize(img, (max(1, W // downsample), max(1, H // downsample)), interpolation=cv2.INTER_AREA)
    else:
        small = img
    ms = max(1, int(round(min_size_px / downsample**2)))
    lab_s = felzenszwalb(small, scale=scale, sigma=sigma, min_size=ms, channel_axis=-1 if small.ndim == 3 else None)
    if downsample > 1:
        lab = cv2.resize(lab_s.astype(np.int32), (W, H), interpolation=cv2.INTER_NEAREST)
        lab = refine_boundaries(lab, img, n_iter=1)
    else:
        lab = lab_s
    labels, n, sizes = relabel_compact(lab)
    return Superpixels(labels=labels, n=n, sizes=sizes)


def region_graph(labels: np.ndarray) -> RegionGraph:
    """Region adjacency graph (4-connectivity) of a compact label image, with shared boundaries.

    Parameters
    ----------
    labels : (H, W) int, 0 .. n-1.
    """
    lab = np.asarray(labels)
    if lab.ndim != 2:
        raise ValueError(f"labels must be 2-D, got shape {lab.shape}")
    H, W = lab.shape
    n = int(lab.max()) + 1 if lab.size else 0
    # horizontal and vertical neighbour pairs that straddle a label change (only those are built)
    h = np.flatnonzero(lab[:, 1:] != lab[:, :-1])
    pa_h = h + h // max(W - 1, 1)  # (row, col) in the (H, W-1) grid → row * W + col
    v = np.flatnonzero(lab[1:, :] != lab[:-1, :])  # (H-1, W) grid: same flat index as the image
    pa = np.concatenate([pa_h, v]).astype(np.int64)
    pb = np.concatenate([pa_h + 1, v + W]).astype(np.int64)
    flat = lab.ravel().astype(np.int64)
    la, lb = flat[pa], flat[pb]
    swap = la > lb
    lo = np.where(swap, lb, la)
    hi = np.where(swap, la, lb)
    px_lo = np.where(swap, pb, pa)
    px_hi = np.where(swap, pa, pb)
    key = lo * max(n, 1) + hi
    order = np.argsort(key, kind="stable")
    key = key[order]
    # runs of equal keys in the sorted order (no second sort by np.unique)
    start = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]])) if key.size else np.zeros(0, np.int64)
    counts = np.diff(np.concatenate([start, [key.size]]))
    uniq = key[start]
    edges = np.stack([uniq // max(n, 1), uniq % max(n, 1)], 1).astype(np.int32)
    ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    bpx = np.stack([px_lo[order], px_hi[order]], 1)
    return RegionGraph(n=n, edges=edges.reshape(-1, 2), boundary_count=counts.astype(np.int64), boundary_ptr=ptr, boundary_px=bpx)
