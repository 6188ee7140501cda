"""Per-pixel appearance features (colour + a Gabor bank) and per-superpixel Gaussians.

The paper (Low & Manzanera 2010, §IV-B) uses RGB and 20 Gabor filters, 5 high frequencies × 4
orientations 45° apart. Here each filter is a complex Gabor with an isotropic Gaussian envelope
(σ = 0.56 λ, one octave of bandwidth); its response magnitude (local energy at that frequency and
orientation) is the texture feature. An isotropic complex Gabor is separable in x and y for every
orientation, so the bank runs as 1-D filters (cv2.sepFilter2D): ~19 ms at 320×240 on one core, the
same as a DFT implementation and without its wrap-around at the borders.

Feature units: colour channels are divided by 255; Gabor magnitudes m (grey levels) become
``log1p(m / 8)`` because texture energies are heavy-tailed and a Gaussian fits their log better.
Both end up with within-region spreads of ~0.02–0.3, so one isotropic regulariser suits all.

Local colour (optional, ``colour_sigma_px`` > 0; off by default). The colour features become the
image blurred by a Gaussian, the local tint rather than the pixel's own. A textured surface's pixels
scatter widely in colour (light and dark blades of grass), and that scatter becomes the covariance
C(n) against which the paper's eq. 2 measures a region's *mean* colour, so a hedge at two thirds of
the lawn's brightness lies well inside the lawn's pixel ellipsoid; blurring (linear: region means
change only within ~σ of a boundary) shrinks that covariance to the variation of the local tint.
At σ = 3 px it raised the landing field's world-model and appearance-MRF J on four development
seeds, but lowered all three methods on the reported seed and the motion-aware MRF on three of five
seeds, so it is off by default (docs/surfaces.md, "Local colour").

Texture contrast (optional, ``contrast=True``; off by default). Each magnitude is divided by the
local mean luminance L under that filter's own envelope and rescaled to mid-grey,
m · (128 + f) / (L + f), f = 8 grey levels (``CONTRAST_FLOOR_GREY``, so that near-black regions
do not turn sensor noise into texture). A change of illumination (a shadow, the camera's exposure)
then scales energy and luminance alike and leaves the texture features as they were. On the
landing field it helped the appearance MRF on five of six seeds but not the world model alone nor
the motion-aware MRF, the product's classifier (docs/surfaces.md, "Texture contrast"), so the raw
energy stays the default.

Steering (downward camera). A downward camera that yaws rotates the image of the ground about the
principal point, so a bank with fixed image orientations sees one surface as different textures at
different headings. The vehicle knows its heading, so the bank is steered: :meth:`GaborBank.steered`
turns every orientation by the direction in which world north appears in the image
(:func:`north_in_image_deg`); filter k then measures the ground's energy along the world direction
k·45° from north whatever the heading. The forward corridor camera keeps the fixed bank (its view of
the floor is a perspective one, not a rotation).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["GaborBank", "north_in_image_deg", "pixel_features", "region_means", "region_gaussians", "N_COLOUR"]

N_COLOUR = 3
#: σ (pixels) of the local colour; 0: the pixel's own colour, as the paper (see the module notes)
COLOUR_SIGMA_PX = 0.0
#: grey levels added to the local luminance before the Gabor energy is divided by it, so that
#: near-black regions do not turn sensor noise into strong texture
CONTRAST_FLOOR_GREY = 8.0


@dataclass(frozen=True, eq=False)
class GaborBank:
    """A bank of complex Gabor filters, stored as separable 1-D kernels.

    Parameters
    ----------
    wavelengths_px : wavelengths λ of the carrier (pixels); the paper's "5 high frequencies".
    orientations_deg : carrier directions (degrees from the image x axis).
    sigma_per_wavelength : envelope σ as a fraction of λ.
    half_res_from_px : wavelengths at least this long are filtered on the image halved by
        ``cv2.pyrDown`` (with λ/2) and their magnitudes upsampled bilinearly: their energy varies
        slowly, and it halves the bank's cost.
    """

    wavelengths_px: tuple = (2.5, 3.5, 5.0, 7.0, 10.0)
    orientations_deg: tuple = (0.0, 45.0, 90.0, 135.0)
    sigma_per_wavelength: float = 0.56
    half_res_from_px: float = 6.0

    def __post_init__(self):
        if len(self.wavelengths_px) == 0 or min(self.wavelengths_px) < 2.0:
            raise ValueError(f"wavelengths_px must be non-empty and >= 2 px (Nyquist), got {self.wavelengths_px}")
        if len(self.orientations_deg) == 0:
            raise ValueError("orientations_deg must be non-empty")
        # the 1-D kernels, once: (on the halved image?, kernels), wavelength-major; all orientations
        # of a wavelength in one vectorised step (a steered bank is built per frame)
        plan = []
        for lam in self.wavelengths_px:
            half = lam >= self.half_res_from_px
            plan.extend((half, k) for k in self._kernels_all(lam / 2.0 if half else lam, self.orientations_deg))
        object.__setattr__(self, "_plan", tuple(plan))

    def steered(self, offset_deg: float) -> "GaborBank":
        """The same bank with every orientation turned by ``offset_deg`` (degrees, image x toward y)."""
        off = float(offset_deg)
        if not np.isfinite(off):
            raise ValueError(f"offset_deg must be finite, got {offset_deg}")
        return GaborBank(self.wavelengths_px, tuple(float(t) + off for t in self.orientations_deg),
                         self.sigma_per_wavelength, self.half_res_from_px)

    @property
    def n_filters(self) -> int:
        return len(self.wavelengths_px) * len(self.orientations_deg)

    def kernels_1d(self, wavelength_px: float, orientation_deg: float):
        """(cx, sx, cy, sy, env): cos/sin carrier × envelope along x and y, and the bare envelope (float32)."""
        s = self.sigma_per_wavelength * wavelength_px
        r = int(np.ceil(2.5 * s))
        x = np.arange(-r, r + 1, dtype=np.float64)
        env = np.exp(-(x**2) / (2 * s * s))
        env /= env.sum()  # unit DC gain per axis: magnitudes are in grey levels of carrier amplitude
        th = np.radians(orientation_deg)
        kx = 2 * np.pi * np.cos(th) / wavelength_px
        ky = 2 * np.pi * np.sin(th) / wavelength_px
        f = lambda a: a.astype(np.float32)  # noqa: E731
        return f(env * np.cos(kx * x)), f(env * np.sin(kx * x)), f(env * np.cos(ky * x)), f(env * np.sin(ky * x)), f(env)

    def _kernels_all(self, wavelength_px: float, orientations_deg) -> list:
        """:meth:`kernels_1d` for several orientations of one wavelength (same values, one numpy pass)."""
        s = self.sigma_per_wavelength * wavelength_px
        r = int(np.ceil(2.5 * s))
        x = np.arange(-r, r + 1, dtype=np.float64)
        env = np.exp(-(x**2) / (2 * s * s))
        env /= env.sum()
        th = np.radians(np.asarray(orientations_deg, dtype=np.float64))[:, None]
        ax = (2 * np.pi / wavelength_px) * np.cos(th) * x
        ay = (2 * np.pi / wavelength_px) * np.sin(th) * x
        k = (np.stack([np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay)], 1) * env).astype(np.float32)
        e32 = env.astype(np.float32)
        return [(kk[0], kk[1], kk[2], kk[3], e32) for kk in k]

    @staticmethod
    def _pass(cache: dict, src: np.ndarray, src_key, axis: str, k: np.ndarray):
        """1-D correlation of ``src`` along ``axis`` ("x" or "y") with ``k``, cached by kernel.

        Returns ``(array, key, sign)``: the result for ``k`` is ``sign * array`` (a kernel that is
        the negative of one already applied to the same source reuses that pass).
        """
        key = (src_key, axis, k.tobytes())
        if key in cache:
            return cache[key], key, 1.0
        nkey = (src_key, axis, (-k).tobytes())
        if nkey in cache:
            return cache[nkey], nkey, -1.0
        ker = k.reshape(1, -1) if axis == "x" else k.reshape(-1, 1)
        out = cv2.filter2D(src, -1, ker, borderType=cv2.BORDER_REFLECT101)
        cache[key] = out
        return out, key, 1.0

    @classmethod
    def _magnitude(cls, g: np.ndarray, kernels, cache: dict | None = None, root="g") -> np.ndarray:
        """(H, W) float32 magnitude of one complex Gabor response of the float32 image ``g``.

        The complex filter is separable, ``(cx + i sx)(x) · (cy + i sy)(y)``, and is applied as 1-D
        passes shared through ``cache`` between the filters of one wavelength: an axis-aligned
        filter costs 3 passes (the envelope pass is common to its real and imaginary parts), and
        the ±45° pair 6 passes for both (their x passes are the same up to sign, their y passes
        are the same), instead of 4 and 12 with one 2-D separable filter per part.
        """
        cache = {} if cache is None else cache
        cx, sx, cy, sy, _ = kernels
        P = cls._pass
        if np.abs(sy).max() < 1e-6:  # carrier along x only: the y kernel is the bare envelope
            t, kt, _ = P(cache, g, root, "y", cy)
            re, _, _ = P(cache, t, kt, "x", cx)
            im, _, _ = P(cache, t, kt, "x", sx)
        elif np.abs(sx).max() < 1e-6:  # carrier along y only
            t, kt, _ = P(cache, g, root, "x", cx)
            re, _, _ = P(cache, t, kt, "y", cy)
            im, _, _ = P(cache, t, kt, "y", sy)
        else:  # Re = A*cy - B*sy, Im = A*sy + B*cy with A = g*cx, B = g*sx along x
            A, ka, sa = P(cache, g, root, "x", cx)
            B, kb, sb = P(cache, g, root, "x", sx)
            Acy, _, s1 = P(cache, A, ka, "y", cy)
            Bsy, _, s2 = P(cache, B, kb, "y", sy)
            Asy, _, s3 = P(cache, A, ka, "y", sy)
            Bcy, _, s4 = P(cache, B, kb, "y", cy)
            re = cv2.addWeighted(Acy, sa * s1, Bsy, -sb * s2, 0.0)
            im = cv2.addWeighted(Asy, sa * s3, Bcy, sb * s4, 0.0)
        return cv2.magnitude(re, im)

    def magnitudes(self, gray: np.ndarray) -> np.ndarray:
        """(H, W, n_filters) float32 response magnitudes (grey levels) of an (H, W) image.

        Filter order: wavelength-major, orientation-minor.
        """
        return cv2.merge(self.magnitude_planes(gray))

    @staticmethod
    def _check_gray(gray: np.ndarray) -> np.ndarray:
        g = np.asarray(gray, dtype=np.float32)
        if g.ndim != 2:
            raise ValueError(f"gray must be HxW, got shape {g.shape}")
        if min(g.shape) < 16:
            raise ValueError(f"image must be at least 16x16 for the Gabor bank, got {g.shape[1]}x{g.shape[0]}")
        return g

    def envelope_means(self, gray: np.ndarray) -> list:
        """Local mean of ``gray`` under each wavelength's envelope: a list of len(wavelengths_px)
        (H, W) float32 planes, computed at the resolution that wavelength's filters use."""
        g = self._check_gray(gray)
        H, W = g.shape
        half = cv2.pyrDown(g) if any(h for h, _ in self._plan) else None
        no = len(self.orientations_deg)
        out = []
        for j in range(len(self.wavelengths_px)):
            use_half, kern = self._plan[j * no]
            env = kern[4]
            if use_half:
                m = cv2.sepFilter2D(half, -1, env, env, borderType=cv2.BORDER_REFLECT101)
                out.append(cv2.resize(m, (W, H), interpolation=cv2.INTER_LINEAR))
            else:
                out.append(cv2.sepFilter2D(g, -1, env, env, borderType=cv2.BORDER_REFLECT101))
        return out

    def magnitude_planes(self, gray: np.ndarray) -> list:
        """The magnitudes of :meth:`magnitudes` as a list of n_filters (H, W) float32 planes."""
        g = self._check_gray(gray)
        H, W = g.shape
        half = cv2.pyrDown(g) if any(h for h, _ in self._plan) else None
        planes = []
        cache: dict = {}
        for (use_half, kern), lam in zip(self._plan, np.repeat(self.wavelengths_px, len(self.orientations_deg))):
            if use_half:
                m = self._magnitude(half, kern, cache, ("h", float(lam)))
                planes.append(cv2.resize(m, (W, H), interpolation=cv2.INTER_LINEAR))
            else:
                planes.append(self._magnitude(g, kern, cache, ("g", float(lam))))
        return planes


def north_in_image_deg(R_ned_cam: np.ndarray) -> float:
    """Direction (degrees from the image x axis toward y, OpenCV frame) in which world north appears.

    The north axis is expressed in camera coordinates and its image-plane part taken; meaningful for
    a camera that looks down (for a level forward camera north is the optical axis).

    Parameters
    ----------
    R_ned_cam : (3, 3) camera attitude (maps camera to NED), e.g. from the autopilot's attitude.
    """
    R = np.asarray(R_ned_cam, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R_ned_cam must be 3x3, got {R.shape}")
    n_cam = R.T @ np.array([1.0, 0.0, 0.0])
    if np.hypot(n_cam[0], n_cam[1]) < 1e-6:
        raise ValueError("north is along the optical axis: the camera does not look down")
    return float(np.degrees(np.arctan2(n_cam[1], n_cam[0])))


def pixel_features(image_bgr: np.ndarray, bank: GaborBank | None = None, contrast: bool = False,
                   colour_sigma_px: float = COLOUR_SIGMA_PX) -> np.ndarray:
    """(H, W, 3 + n_filters) float32 features: B, G, R / 255 then log1p(Gabor energy / 8).

    Parameters
    ----------
    image_bgr : (H, W, 3) uint8 BGR image.
    bank : the Gabor bank (default: the paper's 5 × 4).
    colour_sigma_px : σ (pixels) of the Gaussian that gives each pixel its local colour (see the
        module notes); 0: the pixel's own colour.
    contrast : False (default): the raw magnitude m. True: the texture contrast, the magnitude
        relative to the local mean luminance under the filter's own envelope, rescaled to
        mid-grey: m · (128 + f) / (L + f), with L that mean and f = ``CONTRAST_FLOOR_GREY`` (see
        the module notes).
    """
    img = np.asarray(image_bgr)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image_bgr must be HxWx3 uint8, got {img.shape} {img.dtype}")
    if not (np.isfinite(colour_sigma_px) and colour_sigma_px >= 0):
        raise ValueError(f"colour_sigma_px must be >= 0, got {colour_sigma_px}")
    bank = bank or GaborBank()
    # the ÷8 is applied to the image: the magnitudes are linear in it (one plane scaled, not 20)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32) * np.float32(0.125)
    planes = bank.magnitude_planes(gray)
    if contrast:
        # on the ÷8 image: (m/8)·(128 + f)/(L + f) = m8·(128 + f)/(8·L8 + f)
        f = CONTRAST_FLOOR_GREY
        no = len(bank.orientations_deg)
        for j, loc in enumerate(bank.envelope_means(gray)):
            scale = cv2.divide(128.0 + f, cv2.add(cv2.multiply(loc, 8.0), f))
            for i in range(j * no, (j + 1) * no):
                planes[i] = cv2.multiply(planes[i], scale)
    # per plane and one interleaving merge at the end: cv2.log is vectorised (numpy's float32
    # log1p costs ~16 ms here) and strided writes into a (H, W, d) array cost more than the math
    tex = [cv2.log(cv2.add(m, 1.0)) for m in planes]
    col = cv2.multiply(img.astype(np.float32), 1.0 / 255.0)
    if colour_sigma_px > 0:
        col = cv2.GaussianBlur(col, (0, 0), float(colour_sigma_px), borderType=cv2.BORDER_REFLECT101)
    return cv2.merge(list(cv2.split(col)) + tex)


def _sum_by_label(labels_flat: np.ndarray, X: np.ndarray, n: int) -> np.ndarray:
    """(n, d) float64 per-label column sums of (N, d) X (one sparse product, in X's precision).

    The (n, N) indicator matrix is built in CSC form, whose column pointers are just 0..N (one
    entry per pixel): no sort, unlike a COO → CSR conversion.
    """
    import scipy.sparse as sp

    N = labels_flat.size
    S = sp.csc_array((np.ones(N, X.dtype), np.asarray(labels_flat, np.int32), np.arange(N + 1, dtype=np.int32)),
                     shape=(n, N))
    return np.asarray(S @ X, dtype=np.float64)


def region_means(features: np.ndarray, labels: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-region pixel counts (n,) int64 and feature means (n, d) float64.

    Parameters
    ----------
    features : (H, W, d) per-pixel features.
    labels : (H, W) int region labels 0 .. n-1.
    """
    F = np.asarray(features).reshape(-1, features.shape[-1])
    lab = np.asarray(labels).ravel()
    if lab.size != F.shape[0]:
        raise ValueError(f"labels have {lab.size} pixels, features {F.shape[0]}")
    counts = np.bincount(lab, minlength=n).astype(np.int64)
    sums = _sum_by_label(lab, np.ascontiguousarray(F, dtype=np.float32), n)
    return counts, sums / np.maximum(counts, 1)[:, None]


def region_gaussians(features: np.ndarray, labels: np.ndarray, n: int, mask: np.ndarray | None = None):
    """Per-region Gaussian statistics (count, mean, ML covariance) of the features.

    Parameters
    ----------
    features : (H, W, d) per-pixel features.
    labels : (H, W) int region labels 0 .. n-1.
    mask : optional (H, W) bool, pixels to use (e.g. to leave out pixels of uncertain label).

    Returns
    -------
    (count (n,) int64, mean (n, d) float64, cov (n, d, d) float64); regions with no pixel have
    count 0, mean 0 and covariance 0. Covariances are the unregularised ML (÷ count) estimates, so
    that merging by pooled moments is exact (see ``gaussians.merge``).
    """
    d = features.shape[-1]
    F = np.asarray(features).reshape(-1, d).astype(np.float64)
    lab = np.asarray(labels).ravel().astype(np.int64)
    if mask is not None:
        m = np.asarray(mask).ravel().astype(bool)
        F, lab = F[m], lab[m]
    counts = np.bincount(lab, minlength=n).astype(np.int64)
    # pixels grouped by region (one stable sort), then per region the centred scatter matrix by
    # one BLAS product: a loop over the n regions (not pixels), and no (N, d, d) array
    order = np.argsort(lab, kind="stable")
    Fs = F[order]
    bounds = np.concatenate([[0], np.cumsum(counts)])
    mean = np.zeros((n, d))
    cov = np.zeros((n, d, d))
    for r in np.flatnonzero(counts):
        X = Fs[bounds[r]:bounds[r + 1]]
        mu = X.mean(0)
        Xc = X - mu
        mean[r] = mu
        cov[r] = (Xc.T @ Xc) / counts[r]
    cov = 0.5 * (cov + cov.transpose(0, 2, 1))
    return counts, mean, cov
