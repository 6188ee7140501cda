"""AppearanceSSL in the loop: phases, the training gate, learning a known relation, dictionary
changes, unfamiliar input, save/load."""
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from mav_ssl.appearance.online import AppearanceSSL, training_gate
from mav_ssl.appearance.textons import texton_histogram

TEX = Path(__file__).resolve().parents[1] / "mav_ssl" / "sim" / "data" / "textures"


@pytest.fixture(autouse=True)
def _one_blas_thread():
    with threadpool_limits(1):
        yield


@dataclass(frozen=True)
class Fit:
    """The FlowFit fields the appearance reads."""

    roughness_px: float
    mean_flow_px: float = 3.0
    n_inliers: int = 60
    valid: bool = True
    reason: str = ""
    roughness_rel: float = float("nan")


def _tex(name, tint):
    img = cv2.imread(str(TEX / name), cv2.IMREAD_COLOR)
    img = np.tile(img, (2, 2, 1))[:480, :640]
    return np.clip(img * np.asarray(tint)[None, None, :], 0, 255).astype(np.uint8)


GRASS = _tex("grass.png", (0.55, 0.95, 0.65))
BRICK = _tex("brick.png", (0.75, 0.81, 1.03))


def _frame(rng, ground=GRASS, obstacle=BRICK):
    """A 320x240 view: ground with a rectangle of obstacle texture; returns (image, fraction)."""
    y0, x0 = rng.integers(0, 240), rng.integers(0, 320)
    img = ground[y0:y0 + 240, x0:x0 + 320].copy()
    frac = 0.0
    if rng.random() < 0.7:
        h, w = rng.integers(30, 200), rng.integers(30, 280)
        y, x = rng.integers(0, 240 - h), rng.integers(0, 320 - w)
        img[y:y + h, x:x + w] = obstacle[y:y + h, x:x + w]
        frac = h * w / (240 * 320)
    return img, frac


def _roughness(frac, rng):
    return 0.06 + 1.2 * frac + 0.01 * rng.standard_normal()


def _trained(n_frames=500, seed=0, **kw):
    rng = np.random.default_rng(seed)
    S = AppearanceSSL(rng=seed, **kw)
    for _ in range(n_frames):
        img, frac = _frame(rng)
        S.update(img, Fit(_roughness(frac, rng)))
    return S, rng


def test_training_gate():
    assert training_gate(None).reason == "no flow"
    assert "invalid" in training_gate(Fit(0.1, valid=False, reason="too few corners")).reason
    assert "motion" in training_gate(Fit(0.1, mean_flow_px=0.2)).reason
    assert "inliers" in training_gate(Fit(0.1, n_inliers=3), min_inliers=10).reason
    assert "finite" in training_gate(Fit(float("nan"))).reason
    g = training_gate(Fit(0.25))
    assert g.ok and g.target == 0.25
    assert training_gate(Fit(0.25, roughness_rel=0.08), target="roughness_rel").target == 0.08


def test_phases_then_a_learned_relation_used_in_hover():
    rng = np.random.default_rng(1)
    S = AppearanceSSL(rng=1)
    img, frac = _frame(rng)
    e = S.update(img, Fit(_roughness(frac, rng)))
    assert not e.valid and e.reason == "dictionary not initialised" and e.trained
    phases = []
    for _ in range(600):
        img, frac = _frame(rng)
        e = S.update(img, Fit(_roughness(frac, rng)))
        phases.append(e.phase)
    D = S.dictionary
    assert D.frozen_ and D.freeze_reason_ == "converged"
    assert phases[0] == "dictionary" and phases[-1] == "regression"
    # every stored frame taught the learner once the dictionary froze (refit on recomputed histograms)
    assert S.regressor.n_samples_seen_ == S.n_train == 601
    # hover: no flow at all — appearance still answers, and tracks the true fraction
    fr, est = [], []
    for _ in range(150):
        img, frac = _frame(rng)
        e = S.update(img, None)
        assert not e.trained and e.train_reason == "no flow" and e.valid
        fr.append(frac)
        est.append(S.estimate(img, window_px=None).roughness)
    assert np.corrcoef(fr, est)[0, 1] > 0.9
    fr, est = np.array(fr), np.array(est)
    # and in the learner's unit: ε̂ ≈ 0.06 + 1.2·fraction
    assert np.median(np.abs(est - (0.06 + 1.2 * fr))) < 0.05


def test_untrustworthy_frames_never_teach():
    rng = np.random.default_rng(2)
    S = AppearanceSSL(rng=2)
    for i in range(600):
        img, frac = _frame(rng)
        if i % 3 == 0:   # poisoned labels on frames the gate must reject
            bad = [Fit(100.0, valid=False, reason="x"), Fit(100.0, mean_flow_px=0.1), None][(i // 3) % 3]
            e = S.update(img, bad)
            assert not e.trained
        else:
            S.update(img, Fit(_roughness(frac, rng)))
    assert S.n_train == 400
    H = np.stack([S.estimate(_frame(rng)[0], window_px=None).histogram for _ in range(50)])
    assert S.regressor.predict(H).max() < 2.0


def test_a_changed_dictionary_recomputes_the_training_histograms():
    S, rng = _trained()
    D = S.dictionary
    v0 = D.version_
    D.unfreeze()
    for _ in range(30):
        img, frac = _frame(rng)
        e = S.update(img, Fit(_roughness(frac, rng)))
    assert D.version_ > v0 and not D.frozen_
    assert S._fit_version == v0           # learners untouched while the dictionary moves ...
    D.freeze()
    img, frac = _frame(rng)
    S.update(img, Fit(_roughness(frac, rng)))
    assert S._fit_version == D.version_   # ... and refitted once it settles
    # every stored histogram is now of the new dictionary: those made under an older one were
    # recomputed from the frame's stored patches; the frame learnt after freezing kept its own
    buf = S._buf
    assert set(buf.version) == {D.version_}
    P = buf.all_patches(D.patch_px)
    n = buf.luma[0].shape[1]
    for i in (0, len(buf) // 2):               # made before the unfreeze
        sl = P.take(np.arange(i * n, (i + 1) * n))
        np.testing.assert_allclose(buf.hist[i], texton_histogram(D.label_patches(sl), D.n_textons))
    assert S.estimate(img, window_px=None).histogram == pytest.approx(buf.hist[-1], abs=1e-12)


def test_concurrent_mode_learns_before_the_dictionary_freezes():
    rng = np.random.default_rng(3)
    S = AppearanceSSL(rng=3, concurrent=True, refit_every=25)
    stale = []
    for _ in range(200):
        img, frac = _frame(rng)
        e = S.update(img, Fit(_roughness(frac, rng)))
        if e.valid:
            stale.append(e.stale)
    assert not S.dictionary.frozen_         # 200 frames: still learning textons ...
    assert S.fitted and any(stale)          # ... yet a (flagged) estimate is available


def test_unfamiliar_texture_raises_the_entropy():
    S, rng = _trained()
    S.learning_ = False
    wood = _tex("graffiti.jpg", (1.0, 1.0, 1.0))
    gravel = _tex("gravel.png", (1.1, 0.95, 0.85))
    H_known, H_new, f_known, f_new = [], [], [], []
    for _ in range(60):
        a = S.estimate(_frame(rng)[0], window_px=None)
        b = S.estimate(_frame(rng, gravel, wood)[0], window_px=None)
        H_known.append(a.entropy_bits)
        H_new.append(b.entropy_bits)
        f_known.append(a.familiar_fraction)
        f_new.append(b.familiar_fraction)
    assert np.mean(f_known) > 0.9 and np.mean(f_new) < 0.5
    assert np.mean(H_new) > np.mean(H_known) + 0.2


def test_save_load(tmp_path):
    S, rng = _trained()
    S.save(tmp_path / "m")
    T = AppearanceSSL.load(tmp_path / "m")
    H = np.stack([S.estimate(_frame(rng)[0], window_px=None).histogram for _ in range(20)])
    np.testing.assert_allclose(T.regressor.predict(H), S.regressor.predict(H))
    np.testing.assert_array_equal(T.nb_projection_, S.nb_projection_)
    np.testing.assert_allclose(T.classifier.predict_proba(T.nb_features(H)), S.classifier.predict_proba(S.nb_features(H)))
    assert T.threshold_ == S.threshold_ and T.fitted
    np.testing.assert_array_equal(T.evidence_ref_, S.evidence_ref_)
    assert [T.frame_familiarity(h) for h in H] == [S.frame_familiarity(h) for h in H]
    img = _frame(rng)[0]
    np.testing.assert_array_equal(T.dictionary.label_image(img, 2).labels, S.dictionary.label_image(img, 2).labels)
    np.testing.assert_allclose(T.roughness_map(img).values, S.roughness_map(img).values)
    # the loaded model keeps learning
    img, frac = _frame(rng)
    assert T.update(img, Fit(_roughness(frac, rng))).trained


def test_bad_configuration_raises():
    with pytest.raises(ValueError, match="target"):
        AppearanceSSL(target="eps")
    with pytest.raises(ValueError, match="threshold"):
        AppearanceSSL(threshold="median")
    with pytest.raises(ValueError, match="learner is not fitted|before the learner"):
        AppearanceSSL().roughness_map(GRASS[:240, :320])


def test_non_linear_learner_gets_the_papers_window_map():
    """A kNN learner is not linear in the histogram, so the fast per-texton map cannot serve it:
    its dense map is the paper's sliding-window procedure, window for window."""
    from mav_ssl.appearance.dense_map import sliding_window_map
    from mav_ssl.appearance.online import AppearanceSSL, default_dictionary
    from mav_ssl.appearance.regression import KNNRoughnessRegressor

    class Fit:  # a trustworthy flow label
        valid, reason, mean_flow_px, n_inliers, roughness_rel = True, "", 3.0, 100, float("nan")

        def __init__(self, eps):
            self.roughness_px = eps

    rng = np.random.default_rng(3)
    tex = cv2.imread(str(TEX / "gravel.png"))
    frames = [np.ascontiguousarray(np.roll(tex, 17 * k, axis=1)[:240, :320]) for k in range(6)]
    D = default_dictionary(rng)
    S = AppearanceSSL(D, regressor=KNNRoughnessRegressor(), min_train=4, refit_every=10 ** 9)
    for i in range(600):
        S.update(frames[i % len(frames)], Fit(float(rng.uniform(0.05, 1.0))))
        if D.frozen_ and S.fitted:
            break
    if not S.fitted:
        D.freeze()
        for f in frames:
            S.update(f, Fit(float(rng.uniform(0.05, 1.0))))
    assert S.fitted
    m = S.roughness_map(frames[0])
    ref = sliding_window_map(D, S.regressor, frames[0], S.map_window_px, rng=0)
    np.testing.assert_array_equal(m.values, ref.values)


def test_grid_histograms_count_every_grid_patch_of_the_window():
    S, rng = _trained(n_frames=300)
    D = S.dictionary
    img = _frame(rng)[0]
    luma, chroma = D.channels(img)
    st = S.histogram_stride_px
    for window in (None, (160, 120)):
        got = S.estimate(img, window_px=window)
        # independently: every patch whose corner is on the grid and that lies wholly inside the window
        Hl, Wl = luma.shape
        y0g, x0g = ((Hl - 6) % st) // 2, ((Wl - 6) % st) // 2
        ys, xs = np.meshgrid(np.arange(y0g, Hl - 5, st), np.arange(x0g, Wl - 5, st), indexing="ij")
        if window is not None:
            w, h = window[0] // D.scale, window[1] // D.scale
            wx0, wy0 = (Wl - w) // 2, (Hl - h) // 2
            keep = (ys >= wy0) & (ys + 6 <= wy0 + h) & (xs >= wx0) & (xs + 6 <= wx0 + w)
            ys, xs = ys[keep], xs[keep]
        ps = D.extract((luma, chroma), ys.ravel(), xs.ravel())
        np.testing.assert_allclose(got.histogram, texton_histogram(D.label_patches(ps), D.n_textons), atol=1e-12)


def test_grid_histograms_learn_the_relation_better_than_random_patches():
    # the same frames and labels; histograms from 100 random patches carry sampling noise that the
    # grid does not, so the held-out error of the learned relation must drop
    errs = {}
    for stride in (None, 3):
        S, rng = _trained(n_frames=400, seed=2, histogram_stride_px=stride)
        S.learning_ = False
        test = [_frame(np.random.default_rng(100 + i)) for i in range(80)]
        pred = np.array([S.estimate(img, window_px=None).roughness for img, _ in test])
        truth = np.array([0.06 + 1.2 * f for _, f in test])
        errs[stride] = float(np.sqrt(np.mean((pred - truth) ** 2)))
    assert errs[3] < 0.8 * errs[None], errs


def test_frame_familiarity_ranks_a_histogram_against_the_training_frames():
    S, rng = _trained(n_frames=300)
    S.refit()                                   # reference and classifier from the same buffer
    H = np.stack(S._buf.hist)
    ev = S.classifier.log_evidence(S.nb_features(H))
    # typical training frames are familiar; below the alpha-quantile familiarity falls linearly
    assert S.frame_familiarity(H[int(np.argmax(ev))]) == 1.0
    assert S.frame_familiarity(H[int(np.argmin(ev))]) <= 1.0 / (len(ev) * S.evidence_alpha) + 1e-12
    # a texton combination no training frame had: all mass on the two rarest textons
    rare = np.argsort(H.mean(axis=0))[:2]
    h = np.zeros(H.shape[1])
    h[rare] = 0.5
    assert S.frame_familiarity(h) == 0.0
    est = S._estimate((h, 1.0), False, "")      # every patch familiar, the combination is not
    assert est.entropy_bits == pytest.approx(1.0) and est.entropy_nb_bits < 0.5


def test_naive_bayes_sees_the_textons_grouped_by_learnt_roughness():
    S, rng = _trained(n_frames=300, nb_groups=6, nb_decorrelate=False)
    S.refit()                          # groups are re-derived from the learner at each class refit
    K, G = S.dictionary.n_textons, S.nb_groups
    g = S.nb_groups_
    assert g.shape == (K,) and set(g) == set(range(G))
    w = S.regressor.texton_weights()
    # groups are quantile bins of the weights: every texton of a group weighs at most as much as
    # every texton of the next
    for k in range(G - 1):
        assert w[g == k].max() <= w[g == k + 1].min()
    H = np.stack(S._buf.hist[:20])
    F = S.nb_features(H)
    np.testing.assert_allclose(F, np.stack([H[:, g == k].sum(axis=1) for k in range(G)], axis=1))
    np.testing.assert_allclose(F.sum(axis=1), 1.0)
    # with no grouping the Naive Bayes sees the distribution itself
    S2, _ = _trained(n_frames=300, nb_groups=None, nb_decorrelate=False)
    assert S2.nb_features(H) is H and S2.classifier.n_features_in_ == K


def test_decorrelated_naive_bayes_features_are_uncorrelated_within_each_class():
    for groups in (None, 6):
        S, rng = _trained(n_frames=300, nb_groups=groups)
        S.refit()
        H = np.stack(S._buf.hist)
        cls = S.regressor.predict(H) > S.threshold_
        assert 0 < cls.sum() < len(cls)
        F = S.nb_features(H)
        Q = H if groups is None else H @ np.eye(groups)[S.nb_groups_]     # the texton or group masses
        # they sum to one: that direction carries nothing and is dropped
        assert F.shape[1] <= Q.shape[1] - 1 and S.classifier.n_features_in_ == F.shape[1]
        Fc = np.concatenate([F[cls == c] - F[cls == c].mean(axis=0) for c in (False, True)])
        C = Fc.T @ Fc / len(Fc)
        off = C - np.diag(np.diag(C))
        assert np.abs(off).max() <= 1e-9 * np.abs(np.diag(C)).max()
        # ... and it is a rotation of the masses: the same distances between frames
        d_q = np.linalg.norm(Q[:50, None] - Q[None, :50], axis=-1)
        d_f = np.linalg.norm(F[:50, None] - F[None, :50], axis=-1)
        np.testing.assert_allclose(d_f, d_q, atol=1e-6)
