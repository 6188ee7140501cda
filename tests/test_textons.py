"""Texton dictionary: SOM topology and convergence, k-means, nearest-texton kernel, histograms, I/O."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from mav_ssl.appearance import patches as P
from mav_ssl.appearance.textons import TextonDictionary, texton_histogram

TEX = Path(__file__).resolve().parents[1] / "mav_ssl" / "sim" / "data" / "textures"


def _texture(name, shape=(240, 320), color=False):
    img = cv2.imread(str(TEX / name), cv2.IMREAD_COLOR if color else cv2.IMREAD_GRAYSCALE)
    assert img is not None, name
    reps = (int(np.ceil(shape[0] / img.shape[0])), int(np.ceil(shape[1] / img.shape[1]))) + ((1,) if color else ())
    return np.ascontiguousarray(np.tile(img, reps)[: shape[0], : shape[1]])


def _grid_clusters(rng, n_per=100, noise=0.5, spacing=4.0, shape=(5, 6), d=36):
    """Cluster centres on a regular 2-D grid in a random 2-D plane of R^d."""
    Q, _ = np.linalg.qr(rng.standard_normal((d, 2)))
    gy, gx = np.divmod(np.arange(shape[0] * shape[1]), shape[1])
    centres = (np.stack([gy, gx], 1) * spacing) @ Q.T
    return centres, gy, gx


def test_som_orders_a_chain_along_a_line():
    # Kohonen's classic property: a 1-D map trained on data along a segment ends up ordered.
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal(36), rng.standard_normal(36)
    D = TextonDictionary(n_textons=10, som_shape=(1, 10), decay_patches=5000, rng=1)
    for _ in range(100):
        t = rng.uniform(0, 1, 100)
        D.partial_fit_features(a + t[:, None] * (b - a) * 3 + 0.05 * rng.standard_normal((100, 36)))
    pos = (D.textons_ - a) @ (b - a) / ((b - a) @ (b - a) * 3)
    steps = np.diff(pos)
    assert np.all(steps > 0) or np.all(steps < 0), pos
    # and the chain spans the data (no unit stuck outside)
    assert pos.min() < 0.15 and pos.max() > 0.85


def test_som_recovers_grid_clusters_with_topology_and_freezes():
    rng = np.random.default_rng(3)
    centres, gy, gx = _grid_clusters(rng)
    D = TextonDictionary(n_textons=30, rng=2)
    versions = []
    for _ in range(400):
        lab = rng.integers(0, 30, 100)
        D.partial_fit_features(centres[lab] + 0.5 * rng.standard_normal((100, 36)))
        versions.append(D.version_)
        if D.frozen_:
            break
    assert D.frozen_ and D.freeze_reason_ == "converged"
    dist = np.linalg.norm(centres[:, None, :] - D.textons_[None], axis=2)
    nearest = dist.argmin(axis=1)
    # every cluster has its own texton, well within half the grid spacing
    assert len(set(nearest)) == 30
    assert dist.min(axis=1).max() < 2.0
    # topology: clusters adjacent on their grid have textons adjacent on the map
    my, mx = D.map_yx_[nearest, 0], D.map_yx_[nearest, 1]
    for i in range(30):
        for j in range(30):
            if abs(gy[i] - gy[j]) + abs(gx[i] - gx[j]) == 1:
                assert max(abs(my[i] - my[j]), abs(mx[i] - mx[j])) == 1
    X = centres[rng.integers(0, 30, 2000)] + 0.5 * rng.standard_normal((2000, 36))
    assert D.topographic_error(X) < 0.02
    # frozen: further updates change nothing
    before, v = D.textons_.copy(), D.version_
    D.partial_fit_features(X[:100])
    assert D.version_ == v and np.array_equal(D.textons_, before)
    # learning rate decays: late updates move the textons less than early ones (convergence)
    assert versions[-1] == v


def test_som_changes_less_as_it_learns():
    rng = np.random.default_rng(4)
    centres, _, _ = _grid_clusters(rng)
    D = TextonDictionary(n_textons=30, rng=0, tol=0.0)
    moves = []
    for _ in range(300):
        before = getattr(D, "textons_", None)
        before = None if before is None else before.copy()
        D.partial_fit_features(centres[rng.integers(0, 30, 100)] + 0.5 * rng.standard_normal((100, 36)))
        if before is not None:
            moves.append(np.linalg.norm(D.textons_ - before))
    moves = np.array(moves)
    assert moves[-50:].mean() < 0.1 * moves[:20].mean()


def test_kmeans_recovers_separated_clusters():
    rng = np.random.default_rng(5)
    centres = rng.standard_normal((8, 36)) * 4.0
    D = TextonDictionary(n_textons=8, method="kmeans", rng=1, decay_patches=3000, check_patches=1000)
    for _ in range(200):
        D.partial_fit_features(centres[rng.integers(0, 8, 100)] + 0.3 * rng.standard_normal((100, 36)))
        if D.frozen_:
            break
    assert D.frozen_
    dist = np.linalg.norm(centres[:, None, :] - D.textons_[None], axis=2)
    assert len(set(dist.argmin(1))) == 8
    # the mean of ~1000+ samples of noise 0.3 per axis is within ~0.1 of the true centre
    assert dist.min(axis=1).max() < 0.3


def test_histogram_sums_to_one_and_counts_labels():
    labels = np.array([0, 2, 2, 5, 5, 5])
    h = texton_histogram(labels, 6)
    assert h.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(h, [1 / 6, 0, 2 / 6, 0, 0, 3 / 6])
    with pytest.raises(ValueError):
        texton_histogram(np.array([], int), 6)


def _fitted_dictionary(color="gray", **kw):
    grass = _texture("grass.png", color=color == "yuv")
    brick = _texture("brick.png", color=color == "yuv")
    D = TextonDictionary(color=color, window_px=None, rng=0, **kw)
    rng = np.random.default_rng(0)
    for i in range(120):
        img = grass.copy()
        y, x = rng.integers(0, 120), rng.integers(0, 160)
        img[y:y + 120, x:x + 160] = brick[y:y + 120, x:x + 160]
        D.partial_fit(img)
    return D, grass, brick


def test_transform_is_a_distribution_over_the_central_window():
    D, grass, _ = _fitted_dictionary()
    h = D.transform(grass, n_patches=80, window_px=(160, 120))
    assert h.shape == (30,) and h.sum() == pytest.approx(1.0) and np.all(h >= 0)
    assert np.all(np.isclose(h * 80, np.round(h * 80)))       # counts of 80 patches
    # a flat central window: every patch there is the same (zero) feature -> one texton only
    img = grass.copy()
    img[60:180, 80:240] = 128
    h = D.transform(img, n_patches=100, window_px=(160, 120))
    assert h.max() == 1.0
    # ... but a window that reaches the grass sees more
    assert D.transform(img, n_patches=200, window_px=(240, 180)).max() < 1.0


@pytest.mark.parametrize("color,brightness", [("gray", None), ("yuv", None), ("gray", 3.0), ("yuv", 3.0)])
def test_nearest_texton_kernel_matches_brute_force(color, brightness):
    D, grass, brick = _fitted_dictionary(color, brightness_scale=brightness)
    img = grass.copy()
    img[40:200, 100:220] = brick[40:200, 100:220]
    ps = D.sample(img, 3000, window_px=None)
    X = ps.features().astype(np.float64)
    C = D.textons_.astype(np.float64)
    d2 = ((X[:, None, :] - C[None]) ** 2).sum(-1)
    brute = d2.argmin(1)
    got = D.label_patches(ps)
    srt = np.sort(d2, axis=1)
    # not a near-tie: the packed kernel resolves scores x·c - |c|²/2 + B to 2**-18 of their size
    # (B bounds the score; absolute features make it larger), i.e. d² to 2 · 2**-18 · (B + d²/2)
    clear = (srt[:, 1] - srt[:, 0]) > 8 * 2.0 ** -18 * (D._B + srt[:, 1])
    assert clear.mean() > 0.98
    np.testing.assert_array_equal(got[clear], brute[clear])
    # and the distance it reports: to that texton, without the brightness term when kept
    _, d2_got = D.label_patches(ps, return_d2=True)
    keep = np.ones(X.shape[1], bool)
    if brightness is not None:
        keep[36] = False
    ref = ((X[:, keep] - C[got][:, keep]) ** 2).sum(1)
    # the packed maximum keeps the score s·(x·c - |c|²/2 + B) to 2**-18 of itself (< 2B): d² to 4·2**-18·B
    np.testing.assert_allclose(d2_got, ref, rtol=1e-5, atol=4 * 2.0 ** -18 * D._B)


@pytest.mark.parametrize("color,stride,brightness", [("gray", 1, None), ("gray", 3, None), ("yuv", 2, None),
                                                     ("yuv", 3, 3.0)])
def test_dense_and_sparse_paths_label_identically(color, stride, brightness):
    D, grass, brick = _fitted_dictionary(color, brightness_scale=brightness)
    img = grass.copy()
    img[30:150, 50:250] = brick[30:150, 50:250]
    grid = D.label_image(img, stride_px=stride)
    Hg, Wg = grid.labels.shape
    rng = np.random.default_rng(1)
    i, j = rng.integers(0, Hg, 500), rng.integers(0, Wg, 500)
    ys, xs = grid.origin_yx_px[0] + stride * i, grid.origin_yx_px[1] + stride * j
    luma, chroma = P.to_channels(img, color)
    ps = P.extract_patches(luma, P.chroma_patch_sums(chroma, D.patch_px), ys, xs, D.patch_px, D.contrast_eps,
                           D.chroma_scale, brightness)
    np.testing.assert_array_equal(D.label_patches(ps), grid.labels[i, j])


def test_kept_brightness_is_an_absolute_feature():
    D, grass, _ = _fitted_dictionary(brightness_scale=4.0)
    dark = (grass // 2 + 40).astype(np.uint8)
    luma, _ = P.to_channels(dark, "gray")
    ys, xs = np.array([10, 50, 90]), np.array([20, 60, 100])
    a = P.extract_patches(luma, None, ys, xs, 6, D.contrast_eps, D.chroma_scale, 4.0).features()
    b = P.extract_patches(luma + np.uint8(60), None, ys, xs, 6, D.contrast_eps, D.chroma_scale, 4.0).features()
    np.testing.assert_allclose(a[:, :36], b[:, :36], atol=1e-5)        # the pattern is still normalised
    np.testing.assert_allclose(b[:, 36] - a[:, 36], 60.0 / 4.0, atol=1e-4)   # brightness: 60 grey levels = 15 units
    mean = luma[ys[:, None] + np.arange(6)[None], :][np.arange(3)[:, None], :, xs[:, None] + np.arange(6)]
    np.testing.assert_allclose(a[:, 36], (mean.reshape(3, -1).mean(1) - 128.0) / 4.0, atol=1e-4)
    # and it separates what the normalised textons cannot
    lab_dark = D.label_image(dark, stride_px=2).labels
    lab_bright = D.label_image(dark + np.uint8(60), stride_px=2).labels
    assert np.mean(lab_dark != lab_bright) > 0.5


@pytest.mark.parametrize("level,stride,window", [(0, 3, (160, 120)), (1, 3, (160, 120)), (1, 2, (101, 77)),
                                                 (0, 1, None), (1, 4, (320, 240))])
def test_grid_window_cells_are_the_patches_wholly_inside_the_window(level, stride, window):
    D, grass, _ = _fitted_dictionary()
    D.pyramid_level = level
    grid = D.label_image(grass, stride_px=stride)
    rows, cols = grid.window_cells(window)
    Hg, Wg = grid.labels.shape
    ys = grid.origin_yx_px[0] + stride * np.arange(Hg)
    xs = grid.origin_yx_px[1] + stride * np.arange(Wg)
    wl = None if window is None else (window[0] >> level, window[1] >> level)
    x0, y0, w, h = P.central_window(grid.level_hw, wl)
    inside_y = (ys >= y0) & (ys + 6 <= y0 + h)
    inside_x = (xs >= x0) & (xs + 6 <= x0 + w)
    np.testing.assert_array_equal(np.arange(Hg)[rows], np.flatnonzero(inside_y))
    np.testing.assert_array_equal(np.arange(Wg)[cols], np.flatnonzero(inside_x))


def test_patch_features_ignore_brightness():
    D, grass, brick = _fitted_dictionary()
    img = (grass // 2 + 40).astype(np.uint8)           # no clipping either way
    a = D.label_image(img, stride_px=2).labels
    b = D.label_image(img + np.uint8(60), stride_px=2).labels
    np.testing.assert_array_equal(a, b)


def test_version_freeze_unfreeze_and_save_load(tmp_path):
    D, grass, brick = _fitted_dictionary()
    D.freeze()
    v = D.version_
    D.partial_fit(brick)
    assert D.version_ == v
    path = D.save(tmp_path / "dict.npz")
    E = TextonDictionary.load(path)
    assert E.version_ == v and E.frozen_ and E.get_params()["color"] == "gray"
    np.testing.assert_array_equal(E.textons_, D.textons_)
    np.testing.assert_array_equal(E.label_image(grass, 2).labels, D.label_image(grass, 2).labels)
    E.unfreeze()
    E.partial_fit(brick)
    assert E.version_ == v + 1 and not E.frozen_


def test_bad_inputs_raise_clear_errors():
    D, grass, _ = _fitted_dictionary()
    with pytest.raises(ValueError, match="uint8"):
        D.transform(grass.astype(np.float32))
    with pytest.raises(ValueError, match="BGR"):
        TextonDictionary(color="yuv").partial_fit(grass)
    with pytest.raises(ValueError, match="n_textons"):
        TextonDictionary(n_textons=2000).partial_fit(np.dstack([grass] * 3))
    with pytest.raises(ValueError, match="not fitted"):
        TextonDictionary().transform(grass)
    with pytest.raises(ValueError, match="smaller"):
        D.transform(grass[:4, :4])


@pytest.mark.parametrize("K", [2, 30, 32, 33, 48, 64, 100])
def test_packed_argmax_matches_numpy_argmax_beyond_32_rows(K):
    from mav_ssl.appearance.textons import _argmax_positive_packed
    rng = np.random.default_rng(K)
    S = rng.uniform(1.0, 50.0, size=(K, 5000)).astype(np.float32)
    want = np.argmax(S, axis=0)
    srt = np.sort(S.astype(np.float64), axis=0)
    clear = (srt[-1] - srt[-2]) > 1e-4 * srt[-1]   # not a near-tie at the index bits' resolution
    assert clear.mean() > 0.9
    got = _argmax_positive_packed(S.copy())
    assert got.min() >= 0 and got.max() < K
    np.testing.assert_array_equal(got[clear], want[clear])


def test_dictionary_of_64_textons_labels_like_brute_force():
    grass, brick = _texture("grass.png"), _texture("brick.png")
    D = TextonDictionary(n_textons=64, rng=3, decay_patches=3000)
    for _ in range(30):
        D.partial_fit(grass)
        D.partial_fit(brick)
    img = grass.copy()
    img[40:200, 100:220] = brick[40:200, 100:220]
    ps = D.sample(img, 3000, window_px=None)
    X = ps.features().astype(np.float64)
    d2 = ((X[:, None, :] - D.textons_.astype(np.float64)[None]) ** 2).sum(-1)
    srt = np.sort(d2, axis=1)
    clear = (srt[:, 1] - srt[:, 0]) > 1e-3 * (1 + srt[:, 0])
    assert clear.mean() > 0.95
    got = D.label_patches(ps)
    assert got.max() >= 32                      # indices above the old 5-bit cap are produced
    np.testing.assert_array_equal(got[clear], d2.argmin(1)[clear])


def test_novelty_threshold_comes_from_an_even_sample_of_the_whole_flight():
    rng = np.random.default_rng(5)
    D = TextonDictionary(n_textons=4, patch_px=2, init_patches=4, check_patches=10 ** 9, rng=0)
    batches = [rng.standard_normal((int(rng.integers(30, 130)), 4)).astype(np.float32) for _ in range(300)]
    for X in batches:
        D.partial_fit_features(X)
    seen = np.concatenate(batches)
    st = D._novelty_stride
    assert st > 1 and D._novelty_sample.shape[0] <= 8000
    # exactly every st-th patch of everything learned from (the initial batch included)
    np.testing.assert_array_equal(D._novelty_sample, seen[::st][: D._novelty_sample.shape[0]])
    assert D._novelty_sample.shape[0] >= seen[::st].shape[0] - 1
