"""Dense roughness map: the fast map equals the window-histogram regression; the paper's sliding
window agrees within its sampling noise; maps find a planted obstacle."""
from pathlib import Path

import cv2
import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from mav_ssl.appearance import dense_map as dm
from mav_ssl.appearance.regression import KNNRoughnessRegressor, LinearRoughnessRegressor
from mav_ssl.appearance.textons import TextonDictionary

TEX = Path(__file__).resolve().parents[1] / "mav_ssl" / "sim" / "data" / "textures"


@pytest.fixture(autouse=True)
def _one_blas_thread():
    with threadpool_limits(1):
        yield


def _tile(name, color):
    img = cv2.imread(str(TEX / name), cv2.IMREAD_COLOR if color else cv2.IMREAD_GRAYSCALE)
    reps = (1, 1, 1) if color else (1, 1)
    return np.ascontiguousarray(np.tile(img, reps)[:240, :320])


def _scene(rng, grass, brick, box=None):
    """Grass with a brick rectangle; returns the image and its truth mask."""
    img = grass.copy()
    if box is None:
        h, w = rng.integers(40, 140), rng.integers(40, 180)
        y, x = rng.integers(0, 240 - h), rng.integers(0, 320 - w)
    else:
        y, x, h, w = box
    img[y:y + h, x:x + w] = brick[y:y + h, x:x + w]
    mask = np.zeros(img.shape[:2], bool)
    mask[y:y + h, x:x + w] = True
    return img, mask


def _learned(color="gray", level=0):
    """Dictionary and learner trained on composites whose 'roughness' is the brick fraction."""
    grass, brick = _tile("grass.png", color == "yuv"), _tile("brick.png", color == "yuv")
    rng = np.random.default_rng(0)
    D = TextonDictionary(color=color, pyramid_level=level, window_px=None, rng=1)
    scenes = [_scene(rng, grass, brick) for _ in range(150)]
    for img, _ in scenes:
        D.partial_fit(img)
    D.freeze()
    H = np.stack([D.transform(img, 200, window_px=None) for img, _ in scenes])
    y = np.array([m.mean() for _, m in scenes])
    return D, LinearRoughnessRegressor().fit(H, y), grass, brick


@pytest.mark.parametrize("color,level,stride", [("gray", 0, 1), ("gray", 0, 2), ("gray", 0, 3), ("yuv", 1, 2)])
def test_fast_map_equals_window_histogram_regression_at_window_centres(color, level, stride):
    D, reg, grass, brick = _learned(color, level)
    img, _ = _scene(np.random.default_rng(7), grass, brick, box=(60, 90, 100, 130))
    M = dm.roughness_map(D, reg, img, window_px=50, stride_px=stride)
    Hm, Wm = M.values.shape
    rng = np.random.default_rng(3)
    cells = np.c_[rng.integers(0, Hm, 12), rng.integers(0, Wm, 12)]
    cells = np.r_[cells, [[0, 0], [Hm - 1, Wm - 1], [0, Wm - 1], [Hm // 2, Wm // 2]]]   # incl. clipped windows
    ref = dm.window_regression(D, reg, img, cells, window_px=50, stride_px=stride)
    np.testing.assert_allclose(M.values[cells[:, 0], cells[:, 1]], ref, rtol=0, atol=1e-9)


@pytest.mark.parametrize("level,window,stride", [(0, 50, 2), (0, 51, 3), (1, 50, 2)])
def test_map_coordinates_and_resampling(level, window, stride):
    from scipy.ndimage import map_coordinates

    D, reg, grass, brick = _learned("gray", level)
    img, _ = _scene(np.random.default_rng(8), grass, brick, box=(60, 90, 100, 130))
    M = dm.roughness_map(D, reg, img, window_px=window, stride_px=stride)
    # a window's centre is the mean of the centres of the patches it averages (full-resolution px)
    s = D.scale
    for cell in [(16, 25), (M.values.shape[0] // 2, M.values.shape[1] // 2)]:   # interior: window not clipped
        ys, xs = dm.window_cells(D.channels(img)[0].shape, 6, stride, window // s, cell)
        # a level pixel is the mean of an s x s block: its centre is s·i + (s - 1)/2
        assert M.centres_y_px[cell[0]] == pytest.approx(s * (ys.mean() + 2.5) + (s - 1) / 2)
        assert M.centres_x_px[cell[1]] == pytest.approx(s * (xs.mean() + 2.5) + (s - 1) / 2)
    # to_image is bilinear interpolation between window centres, edges held (independent: scipy)
    yy, xx = np.mgrid[0:240, 0:320]
    fy = (yy - M.centres_y_px[0]) / M.step_px
    fx = (xx - M.centres_x_px[0]) / M.step_px
    ref = map_coordinates(M.values, [fy.ravel(), fx.ravel()], order=1, mode="nearest").reshape(240, 320)
    np.testing.assert_allclose(M.to_image(), ref, atol=2e-3 * np.ptp(M.values))


def test_paper_sliding_window_agrees_within_its_sampling_noise():
    D, reg, grass, brick = _learned()
    img, _ = _scene(np.random.default_rng(9), grass, brick, box=(50, 100, 120, 120))
    paper = dm.sliding_window_map(D, reg, img, window_px=50, step_px=4, n_patches=50, rng=0)
    fast = dm.roughness_map(D, reg, img, window_px=50, stride_px=1)
    # paper window (top-left wy, wx) contains patches with top-left in [wy, wy+44]; the fast map's
    # cell with the same centre averages all of them: compare there.
    w = reg.texton_weights()
    labels = D.label_image(img, 1).labels
    sd = []
    diffs = []
    for a, yc in enumerate(paper.centres_y_px):
        for b, xc in enumerate(paper.centres_x_px):
            wy, wx = int(yc - 24.5), int(xc - 24.5)
            v = w[labels[wy:wy + 45, wx:wx + 45]]
            diffs.append(paper.values[a, b] - v.mean())
            sd.append(v.std() / np.sqrt(50))                # std of a 50-patch sample mean
    diffs, sd = np.array(diffs), np.array(sd)
    z = diffs / np.maximum(sd, 1e-9)
    assert abs(z.mean()) < 0.1                              # unbiased
    assert 0.8 < z.std() < 1.2                              # and exactly as noisy as 50 draws are
    # the fast map at the same centres is that exact window mean
    i = np.searchsorted(fast.centres_y_px, paper.centres_y_px)
    j = np.searchsorted(fast.centres_x_px, paper.centres_x_px)
    np.testing.assert_allclose(fast.centres_y_px[i], paper.centres_y_px)
    exact = np.array([w[labels[int(yc - 24.5):int(yc - 24.5) + 45, int(xc - 24.5):int(xc - 24.5) + 45]].mean()
                      for yc in paper.centres_y_px for xc in paper.centres_x_px])
    fast_c = fast.values[np.ix_(i, j)].ravel()
    interior = fast_c == fast_c   # all paper windows lie inside the image
    np.testing.assert_allclose(fast_c[interior], exact[interior], atol=1e-9)


def test_fast_map_segments_a_planted_obstacle():
    from sklearn.metrics import roc_auc_score

    D, reg, grass, brick = _learned()
    aucs, ious = [], []
    for seed in range(5):
        g = np.random.default_rng(100 + seed)
        h, w = g.integers(80, 140), g.integers(80, 180)          # larger than the 50 px window
        img, mask = _scene(g, grass, brick, box=(g.integers(0, 240 - h), g.integers(0, 320 - w), h, w))
        v = dm.roughness_map(D, reg, img, window_px=50, stride_px=2).to_image()
        aucs.append(roc_auc_score(mask.ravel(), v.ravel()))
        m = v > 0.5                                               # half brick, in the learner's unit
        ious.append((m & mask).sum() / (m | mask).sum())
    assert min(aucs) > 0.9
    assert np.mean(ious) > 0.6


def test_fast_map_needs_a_linear_learner():
    D, reg, grass, brick = _learned()
    knn = KNNRoughnessRegressor().fit(np.eye(30), np.arange(30.0))
    with pytest.raises(ValueError, match="linear"):
        dm.roughness_map(D, knn, grass)
    # the paper's procedure works with it
    assert dm.sliding_window_map(D, knn, grass, rng=0).values.shape == (48, 68)
