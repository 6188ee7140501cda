"""Surface features: the steered Gabor bank (a downward camera's features do not change when it yaws, renderer truth) and the optional texture contrast (closed form, illumination invariance)."""
from pathlib import Path

import numpy as np
import pytest

from mav_ssl.camera import CameraModel, camera_pose
from mav_ssl.geometry import euler_to_R
from mav_ssl.surfaces.features import GaborBank, north_in_image_deg, pixel_features

TEX = Path(__file__).resolve().parents[1] / "mav_ssl" / "sim" / "data" / "textures"


def test_north_in_image_closed_form():
    # default camera: looking down, image top toward the nose; yawing right by psi turns north
    # toward the image's upper left: direction (-sin psi, -cos psi) in (x right, y down)
    cam = CameraModel.default()
    for psi in (0.0, 30.0, 90.0, -120.0, 200.0):
        R, _ = camera_pose(np.zeros(3), euler_to_R(0.0, 0.0, np.radians(psi)), cam)
        got = north_in_image_deg(R)
        want = np.degrees(np.arctan2(-np.cos(np.radians(psi)), -np.sin(np.radians(psi))))
        assert abs((got - want + 180) % 360 - 180) < 1e-9
    with pytest.raises(ValueError):
        north_in_image_deg(np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]]))  # camera z = north: a level forward camera


def test_steered_bank_equals_a_bank_built_with_turned_orientations():
    b = GaborBank().steered(17.0)
    ref = GaborBank(orientations_deg=(17.0, 62.0, 107.0, 152.0))
    g = np.random.default_rng(0).uniform(0, 255, (40, 48)).astype(np.float32)
    for x, y in zip(b.magnitude_planes(g), ref.magnitude_planes(g)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-4)  # 17 + 45 k in float: last-bit kernel differences


def _render(tmp_path, yaw_deg, height_m=5.0):
    from mav_ssl.sim.render import Renderer
    from mav_ssl.sim.scenario import load_scenario

    toml = tmp_path / "flat.toml"
    toml.write_text(f'name = "flat"\n[ground]\ntexture = "{TEX / "brick.png"}"\nscale_m_px = 0.006\n'
                    "[lighting]\nnoise_std = 0.0\n")
    cam = CameraModel.default()
    R, c = camera_pose(np.array([0.3, -0.2, -height_m]), euler_to_R(0.0, 0.0, np.radians(yaw_deg)), cam)
    return Renderer(load_scenario(toml), cam).render(R, c).image, R


def test_steered_features_do_not_change_with_yaw(tmp_path):
    # the same ground from the same point at two headings: the image is rotated about the principal
    # point, so the mean features over a central disc must agree once the bank is steered
    yy, xx = np.mgrid[0:240, 0:320]
    disc = (xx - 159.5) ** 2 + (yy - 119.5) ** 2 < 70**2
    feats = {}
    for yaw in (0.0, 37.0):
        img, R = _render(tmp_path, yaw)
        feats[yaw] = (pixel_features(img, GaborBank().steered(north_in_image_deg(R)))[disc].mean(0),
                      pixel_features(img, GaborBank())[disc].mean(0))
    tex_s = [f[0][3:] for f in feats.values()]
    tex_f = [f[1][3:] for f in feats.values()]
    err_steered = np.abs(tex_s[0] - tex_s[1]).max()
    err_fixed = np.abs(tex_f[0] - tex_f[1]).max()
    spread = np.ptp(tex_s[0])  # how much the features differ between filters of one image
    assert err_steered < 0.05 * spread, (err_steered, spread)
    assert err_fixed > 4 * err_steered  # the oriented texture does change under a fixed bank


def _grating(mean_grey, amplitude, wavelength_px, shape=(96, 128)):
    x = np.arange(shape[1], dtype=np.float64)
    row = mean_grey + amplitude * np.cos(2 * np.pi * x / wavelength_px)
    g = np.round(np.broadcast_to(row, shape)).astype(np.uint8)
    return np.dstack([g, g, g])


def test_texture_contrast_is_energy_over_local_luminance():
    # a vertical grating of known mean L and wavelength λg: the envelope of a filter with λ >= λg
    # passes at most exp(-2π²(0.56)²) ≈ 0.2 % of the carrier, so its local mean is L, and each
    # contrast feature is the raw one scaled by (128 + f)/(L + f)
    from mav_ssl.surfaces.features import CONTRAST_FLOOR_GREY as f

    bank = GaborBank()
    no = len(bank.orientations_deg)
    for L, A, lam_g in ((100.0, 40.0, 5.0), (40.0, 25.0, 5.0), (120.0, 30.0, 2.5)):
        img = _grating(L, A, lam_g)
        cols = [3 + j * no + i for j, lam in enumerate(bank.wavelengths_px) if lam >= lam_g for i in range(no)]
        raw = np.expm1(pixel_features(img, bank, contrast=False)[30:66, 40:88][..., cols].astype(np.float64))
        con = np.expm1(pixel_features(img, bank, contrast=True)[30:66, 40:88][..., cols].astype(np.float64))
        np.testing.assert_allclose(con, raw * (128.0 + f) / (L + f), rtol=5e-3, atol=1e-3)
        # colour is unchanged
        np.testing.assert_array_equal(pixel_features(img, bank, contrast=True)[..., :3], pixel_features(img, bank, contrast=False)[..., :3])


def test_texture_contrast_is_unchanged_by_shadow():
    # the grass photograph at 55 % brightness (the scenarios' shadows): a change of illumination
    # scales the energy m and the local luminance L alike, so only the floor f moves a contrast
    # feature log1p(x): x becomes a·x with a = 0.55 (L + f) / (0.55 L + f), and
    # |log1p(a x) - log1p(x)| <= |log a|. The raw energies move by up to |log 0.55| = 0.6.
    import cv2

    from mav_ssl.surfaces.features import CONTRAST_FLOOR_GREY as f

    img = cv2.resize(cv2.imread(str(TEX / "grass.png")), (320, 240), interpolation=cv2.INTER_AREA)
    dark = np.round(img * 0.55).astype(np.uint8)
    bank = GaborBank()
    no = len(bank.orientations_deg)
    loc = bank.envelope_means(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32))
    log_a = np.stack([np.abs(np.log(0.55 * (L + f) / (0.55 * L + f))) for L in loc for _ in range(no)], -1)
    d_con = np.abs(pixel_features(img, bank, contrast=True)[..., 3:] - pixel_features(dark, bank, contrast=True)[..., 3:])
    d_raw = np.abs(pixel_features(img, bank)[..., 3:] - pixel_features(dark, bank)[..., 3:])
    bound = log_a.mean()
    assert d_con.mean() < bound, (d_con.mean(), bound)
    assert d_raw.mean() > 2 * bound, (d_raw.mean(), bound)


@pytest.mark.parametrize("sigma", [2.0, 3.0])
def test_local_colour_is_the_gaussian_mean_of_the_pixels(sigma):
    # white noise of std s: a 2-D Gaussian mean over it has std s / (2 σ √π) (the kernel's
    # energy 1 / (4 π σ²)), and the same mean colour. The blurred field has ~1 independent value
    # per 4πσ² pixels, ~7000 over the three channels of this image at σ = 3: the std ratio is
    # then known to ~0.9 %, and 4 % is over four standard errors.
    rng = np.random.default_rng(2)
    img = np.clip(np.round(rng.normal(128.0, 30.0, (480, 640, 3))), 0, 255).astype(np.uint8)
    raw = pixel_features(img, colour_sigma_px=0.0)[20:-20, 20:-20, :3].astype(np.float64)
    loc = pixel_features(img, colour_sigma_px=sigma)[20:-20, 20:-20, :3].astype(np.float64)
    ratio = np.sqrt((loc.var((0, 1)) / raw.var((0, 1))).mean())
    np.testing.assert_allclose(ratio, 1.0 / (2.0 * sigma * np.sqrt(np.pi)), rtol=0.04)
    np.testing.assert_allclose(loc.mean((0, 1)), raw.mean((0, 1)), rtol=2e-3)
    # the texture features do not depend on it (to the last bit or so: OpenCV's filters may take
    # differently vectorised paths from call to call)
    np.testing.assert_allclose(pixel_features(img, colour_sigma_px=sigma)[..., 3:], pixel_features(img, colour_sigma_px=0.0)[..., 3:],
                               rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError):
        pixel_features(img, colour_sigma_px=-1.0)
