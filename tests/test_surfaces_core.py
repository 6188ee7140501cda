"""Surfaces: Kelly metric, moment-matched merge, D-Fusion, Mahalanobis, MRF minimisers, superpixels."""
import itertools

import numpy as np
import pytest

from mav_ssl.surfaces.gaussians import GaussianSet, kelly_distance, mahalanobis, merge, pairwise_kelly, whitening
from mav_ssl.surfaces.mrf import MRFProblem, energy, gibbs_anneal, greedy_colouring, solve_graphcut
from mav_ssl.surfaces.superpixels import refine_boundaries, region_graph, segment
from mav_ssl.surfaces.world_model import GROUND, OBSTACLE, WorldModel


def _spd(rng, d, scale=1.0):
    A = rng.normal(size=(d, d))
    return scale * (A @ A.T / d + 0.2 * np.eye(d))


# -- Kelly's merging metric -------------------------------------------------------------------
def test_kelly_symmetric_and_affine_invariant():
    rng = np.random.default_rng(0)
    for _ in range(20):
        d = int(rng.integers(1, 6))
        m1, m2 = rng.normal(size=d), rng.normal(size=d)
        C1, C2 = _spd(rng, d), _spd(rng, d, 3.0)
        r12 = kelly_distance(m1, C1, m2, C2, reg=1e-12)
        r21 = kelly_distance(m2, C2, m1, C1, reg=1e-12)
        assert r12 == pytest.approx(r21, rel=1e-10)
        A = rng.normal(size=(d, d)) + 3 * np.eye(d)
        b = rng.normal(size=d)
        rA = kelly_distance(A @ m1 + b, A @ C1 @ A.T, A @ m2 + b, A @ C2 @ A.T, reg=1e-12)
        assert rA == pytest.approx(r12, rel=1e-6)
    assert kelly_distance(np.ones(3), np.eye(3), np.ones(3), 2 * np.eye(3)) == 0.0


def test_kelly_equals_R_where_R_sigma_ellipsoids_touch_on_centre_line():
    """Closed form: at R = r_ij the point μ_i + (R/a)·d is on both R-σ ellipsoids' surfaces, and
    for a smaller R the two ellipsoids' segments along the centre line do not meet."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        d = int(rng.integers(1, 6))
        m1, m2 = rng.normal(size=d), rng.normal(size=d) * 3
        C1, C2 = _spd(rng, d), _spd(rng, d, 0.5)
        R = kelly_distance(m1, C1, m2, C2, reg=1e-12)
        dv = m2 - m1
        a = np.sqrt(dv @ np.linalg.solve(C1, dv))
        x = m1 + (R / a) * dv  # on ellipsoid 1's surface at radius R by construction ...
        r1 = np.sqrt((x - m1) @ np.linalg.solve(C1, x - m1))
        r2 = np.sqrt((x - m2) @ np.linalg.solve(C2, x - m2))
        assert r1 == pytest.approx(R, rel=1e-9)
        assert r2 == pytest.approx(R, rel=1e-9)  # ... and on ellipsoid 2's: they touch there
        # with 0.99 R the reaches along the line, R/a and R/b of the segment, leave a gap
        b = np.sqrt(dv @ np.linalg.solve(C2, dv))
        assert 0.99 * R / a + 0.99 * R / b < 1.0
        assert R / a + R / b == pytest.approx(1.0, rel=1e-9)


def test_pairwise_kelly_matches_scalar():
    rng = np.random.default_rng(2)
    d = 4
    A = [(rng.normal(size=d), _spd(rng, d)) for _ in range(3)]
    B = [(rng.normal(size=d), _spd(rng, d)) for _ in range(5)]
    reg = 1e-3
    Wa = whitening(np.stack([c for _, c in A]), reg)
    Wb = whitening(np.stack([c for _, c in B]), reg)
    P = pairwise_kelly(np.stack([m for m, _ in A]), Wa, np.stack([m for m, _ in B]), Wb)
    for i, (ma, ca) in enumerate(A):
        for j, (mb, cb) in enumerate(B):
            assert P[i, j] == pytest.approx(kelly_distance(ma, ca, mb, cb, reg=reg), rel=1e-9)


# -- moment-matched merge, Mahalanobis ---------------------------------------------------------
def test_merge_equals_pooled_statistics():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(70, 5)) @ rng.normal(size=(5, 5)) + 2
    Y = rng.normal(size=(30, 5)) * 3 - 1
    n, mu, C = merge(len(X), X.mean(0), np.cov(X.T, bias=True), len(Y), Y.mean(0), np.cov(Y.T, bias=True))
    Z = np.vstack([X, Y])
    assert n == 100
    np.testing.assert_allclose(mu, Z.mean(0), atol=1e-12)
    np.testing.assert_allclose(C, np.cov(Z.T, bias=True), atol=1e-12)


def test_mahalanobis_against_direct_formula():
    rng = np.random.default_rng(4)
    d = 6
    means = rng.normal(size=(4, d))
    covs = np.stack([_spd(rng, d) for _ in range(4)])
    X = rng.normal(size=(7, d))
    reg = 1e-2
    D = mahalanobis(X, means, whitening(covs, reg))
    for p in range(7):
        for n in range(4):
            dv = X[p] - means[n]
            assert D[p, n] == pytest.approx(np.sqrt(dv @ np.linalg.solve(covs[n] + reg * np.eye(d), dv)), rel=1e-9)


# -- D-Fusion world model ----------------------------------------------------------------------
def _regions(rng, centre, n_regions, d=3, n_px=200, spread=0.05):
    """Gaussians of pixel sets drawn around one appearance (so they should fuse)."""
    cnt, mus, covs, pix = [], [], [], []
    for _ in range(n_regions):
        X = centre + spread * rng.normal(size=(n_px, d)) + 0.01 * rng.normal(size=d)
        cnt.append(n_px)
        mus.append(X.mean(0))
        covs.append(np.cov(X.T, bias=True))
        pix.append(X)
    return GaussianSet(np.array(cnt, float), np.array(mus), np.array(covs)), pix


def test_dfusion_merges_same_label_only_and_pools_exactly():
    rng = np.random.default_rng(5)
    g_set, g_pix = _regions(rng, np.array([0.2, 0.5, 0.3]), 6)
    o_set, o_pix = _regions(rng, np.array([0.2, 0.5, 0.3]) + 0.02, 4)  # same look, other label
    far, _ = _regions(rng, np.array([0.9, 0.1, 0.8]), 3)
    G = GaussianSet.concat([g_set, o_set, far])
    labels = np.r_[np.full(6, GROUND), np.full(4, OBSTACLE), np.full(3, GROUND)]
    wm = WorldModel(merge_radius=2.0, reg=1e-6, min_count=0).fit(G, labels)
    # one Gaussian per (appearance, label): close look but different label is never merged
    assert sorted(wm.label_.tolist()) == [OBSTACLE, GROUND, GROUND]
    k = int(np.flatnonzero((wm.label_ == GROUND) & (wm.count_ == 1200))[0])
    P = np.vstack(g_pix)
    np.testing.assert_allclose(wm.mean_[k], P.mean(0), atol=1e-12)
    np.testing.assert_allclose(wm.cov_[k], np.cov(P.T, bias=True), atol=1e-12)
    ko = int(np.flatnonzero(wm.label_ == OBSTACLE)[0])
    np.testing.assert_allclose(wm.cov_[ko], np.cov(np.vstack(o_pix).T, bias=True), atol=1e-12)
    # R = 0 merges nothing that differs
    wm0 = WorldModel(merge_radius=0.0, reg=1e-6, min_count=0, max_per_label=100).fit(G, labels)
    assert wm0.n_gaussians == 13


def test_partial_fit_in_chunks_equals_fit_when_clusters_are_separated():
    rng = np.random.default_rng(6)
    sets = [_regions(rng, c, 4)[0] for c in (np.zeros(3), np.ones(3), np.array([0, 1, 0.0]))]
    G = GaussianSet.concat(sets)
    lab = np.r_[np.full(4, GROUND), np.full(4, OBSTACLE), np.full(4, GROUND)]
    a = WorldModel(merge_radius=2.0, reg=1e-6, min_count=0).fit(G, lab)
    b = WorldModel(merge_radius=2.0, reg=1e-6, min_count=0)
    for idx in (np.arange(0, 12, 2), np.arange(1, 12, 2)):
        b.partial_fit(G.take(idx), lab[idx])
    oa, ob = np.lexsort(a.mean_.T), np.lexsort(b.mean_.T)
    np.testing.assert_allclose(a.mean_[oa], b.mean_[ob], atol=1e-12)
    np.testing.assert_allclose(a.cov_[oa], b.cov_[ob], atol=1e-12)
    np.testing.assert_array_equal(a.label_[oa], b.label_[ob])


def test_prune_keeps_largest_and_classify_confidence(tmp_path):
    rng = np.random.default_rng(7)
    cents = [np.array([i, 0.0, 0.0]) for i in range(5)]
    sets = []
    for i, c in enumerate(cents):
        s, _ = _regions(rng, c, 1, n_px=100 * (i + 1))
        sets.append(s)
    G = GaussianSet.concat(sets)
    lab = np.full(5, GROUND)
    wm = WorldModel(merge_radius=0.5, reg=1e-6, max_per_label=2, min_count=0).fit(G, lab)
    assert sorted(wm.count_.tolist()) == [400.0, 500.0]
    # classification: two labels, confidence is |dmin_obstacle - dmin_ground|
    G2 = GaussianSet.concat([_regions(rng, np.zeros(3), 1)[0], _regions(rng, np.ones(3), 1)[0]])
    wm2 = WorldModel(reg=1e-4, min_count=0).fit(G2, np.array([GROUND, OBSTACLE]))
    X = np.array([[0.0, 0, 0], [1.0, 1, 1], [0.3, 0.3, 0.3]])
    c = wm2.classify(X)
    D = wm2.distances(X)
    assert c.label.tolist() == [GROUND, OBSTACLE, GROUND if D[2, 0] < D[2, 1] else OBSTACLE]
    np.testing.assert_allclose(c.confidence, np.abs(D[:, 1] - D[:, 0]))
    wm2.save(tmp_path / "wm.npz")
    wm3 = WorldModel.load(tmp_path / "wm.npz")
    np.testing.assert_array_equal(wm3.classify(X).label, c.label)
    np.testing.assert_allclose(wm3.classify(X).confidence, c.confidence)
    with pytest.raises(ValueError, match="labels must be"):
        WorldModel().fit(G2, np.array([1, 0]))


# -- MRF -----------------------------------------------------------------------------------------
def _random_problem(rng, n):
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    m = int(rng.integers(1, len(pairs) + 1))
    e = np.array([pairs[k] for k in rng.choice(len(pairs), m, replace=False)])
    h = rng.normal(size=n) * rng.choice([0.01, 1.0, 100.0])
    w = rng.exponential(size=m) * rng.choice([0.01, 1.0, 10.0])
    return MRFProblem(h, e, w)


def test_graphcut_is_the_brute_force_minimum_and_gibbs_never_below():
    rng = np.random.default_rng(8)
    for _ in range(60):
        n = int(rng.integers(2, 10))
        P = _random_problem(rng, n)
        Y = np.array(list(itertools.product([-1, 1], repeat=n)))
        E = energy(P, Y)
        y = solve_graphcut(P)
        assert energy(P, y) <= E.min() + 1e-12 * (1 + abs(E.min()))
        yg, eg = gibbs_anneal(P, np.where(P.field >= 0, 1, -1), rng=int(rng.integers(1 << 30)), n_sweeps=15)
        assert eg == pytest.approx(energy(P, yg))
        assert eg >= E.min() - 1e-12 * (1 + abs(E.min()))


def test_energy_matches_its_definition_and_colouring_is_proper():
    rng = np.random.default_rng(9)
    P = _random_problem(rng, 9)
    y = rng.choice([-1, 1], size=9)
    direct = -sum(P.field[i] * y[i] for i in range(9)) - sum(w * y[i] * y[j] for (i, j), w in zip(P.edges, P.weights))
    assert energy(P, y) == pytest.approx(direct)
    col = greedy_colouring(9, P.edges)
    assert np.all(col[P.edges[:, 0]] != col[P.edges[:, 1]])
    with pytest.raises(ValueError, match="submodular"):
        MRFProblem(np.zeros(2), np.array([[0, 1]]), np.array([-1.0]))


def test_graphcut_on_a_large_chain_matches_dynamic_programming():
    """A chain MRF has an exact Viterbi minimum: an independent check at n = 400."""
    rng = np.random.default_rng(10)
    n = 400
    h = rng.normal(size=n) * 2
    w = rng.exponential(size=n - 1)
    P = MRFProblem(h, np.stack([np.arange(n - 1), np.arange(1, n)], 1), w)
    states = np.array([-1.0, 1.0])
    cost = -h[0] * states
    for i in range(1, n):
        trans = cost[:, None] - w[i - 1] * states[:, None] * states[None, :]
        cost = trans.min(0) - h[i] * states
    assert energy(P, solve_graphcut(P)) == pytest.approx(cost.min(), abs=1e-9)


# -- superpixels and the region graph --------------------------------------------------------
def test_region_graph_edges_and_boundaries_against_a_known_layout():
    lab = np.zeros((6, 9), int)
    lab[:, 3:6] = 1
    lab[:, 6:] = 2
    lab[4:, :3] = 3
    g = region_graph(lab)
    assert g.edges.tolist() == [[0, 1], [0, 3], [1, 2], [1, 3]]
    # 0|1: rows 0-3 (4 pairs); 0/3: 3 columns; 1|2: 6 rows; 1|3: rows 4-5
    assert g.boundary_count.tolist() == [4, 3, 6, 2]
    vals = np.arange(54, dtype=float).reshape(6, 9)
    u = g.boundary_mean(vals)
    assert u[2] == pytest.approx(np.mean([(vals[r, 5] + vals[r, 6]) / 2 for r in range(6)]))
    flat = lab.ravel()
    for e, (a, b) in enumerate(g.edges):
        px = g.boundary_px[g.boundary_ptr[e]:g.boundary_ptr[e + 1]]
        assert np.all(flat[px[:, 0]] == a) and np.all(flat[px[:, 1]] == b)


@pytest.mark.parametrize("downsample, col", [(2, 81), (3, 80), (3, 82), (3, 160)])
def test_segment_follows_a_sharp_edge_and_refinement_restores_it(downsample, col):
    rng = np.random.default_rng(11)
    img = np.full((120, 200, 3), 60, np.uint8)
    img[:, col:] = 190  # the edge falls between columns col-1 and col: off the downsampling grid
    img = np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
    sp = segment(img, scale=100, min_size_px=40, downsample=downsample)
    lab = sp.labels
    # no region straddles the edge
    left = np.unique(lab[:, :col])
    right = np.unique(lab[:, col:])
    assert not set(left.tolist()) & set(right.tolist())
    assert sp.sizes.sum() == 120 * 200 and sp.n == len(np.unique(lab))
    # refinement on its own: a label edge shifted by one pixel is pulled back onto the colour edge
    shifted = np.zeros((120, 200), int)
    shifted[:, col - 1:] = 1
    fixed = refine_boundaries(shifted, img)
    assert np.all(fixed[:, :col] == 0) and np.all(fixed[:, col:] == 1)


# -- features ---------------------------------------------------------------------------------
def test_gabor_bank_equals_direct_2d_complex_filters():
    """The shared separable passes give the same magnitudes as the 2-D complex kernel
    env(x) env(y) exp(i (kx x + ky y)) applied directly (full-resolution wavelengths, any angle)."""
    import cv2

    from mav_ssl.surfaces.features import GaborBank

    rng = np.random.default_rng(12)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (60, 70)).astype(np.float32), (0, 0), 0.7)
    bank = GaborBank(wavelengths_px=(2.5, 4.0), orientations_deg=(0.0, 30.0, 45.0, 90.0, 135.0, -45.0), half_res_from_px=99.0)
    got = bank.magnitudes(img)
    k = 0
    for lam in bank.wavelengths_px:
        for th in bank.orientations_deg:
            cx, sx, cy, sy, env = bank.kernels_1d(lam, th)
            r = (len(env) - 1) // 2
            x = np.arange(-r, r + 1)
            kx, ky = 2 * np.pi * np.cos(np.radians(th)) / lam, 2 * np.pi * np.sin(np.radians(th)) / lam
            K = env[None, :] * env[:, None] * np.exp(1j * (kx * x[None, :] + ky * x[:, None]))  # rows y, cols x
            re = cv2.filter2D(img, cv2.CV_64F, K.real, borderType=cv2.BORDER_REFLECT101)
            im = cv2.filter2D(img, cv2.CV_64F, K.imag, borderType=cv2.BORDER_REFLECT101)
            np.testing.assert_allclose(got[..., k], np.hypot(re, im), atol=2e-3 * img.max())
            k += 1
    assert k == got.shape[2] == bank.n_filters


def _naive_dfusion(G, labels, R, reg, max_per_label, min_count):
    """D-Fusion as the docs state it, one pair at a time with scalar Kelly distances."""
    pool = []  # [count, mean, cov, label, alive]
    for g in np.argsort(-G.count, kind="stable"):
        cand = [k for k, q in enumerate(pool) if q[4] and q[3] == labels[g]]
        r = [kelly_distance(G.mean[g], G.cov[g], pool[k][1], pool[k][2], reg=reg) for k in cand]
        if cand and min(r) <= R:
            k = cand[int(np.argmin(r))]
            pool[k][:3] = merge(pool[k][0], pool[k][1], pool[k][2], G.count[g], G.mean[g], G.cov[g])
            while True:
                others = [o for o, q in enumerate(pool) if q[4] and q[3] == labels[g] and o != k]
                r2 = [kelly_distance(pool[k][1], pool[k][2], pool[o][1], pool[o][2], reg=reg) for o in others]
                if not others or min(r2) > R:
                    break
                o = others[int(np.argmin(r2))]
                pool[k][:3] = merge(pool[k][0], pool[k][1], pool[k][2], pool[o][0], pool[o][1], pool[o][2])
                pool[o][4] = False
        else:
            pool.append([G.count[g], G.mean[g], G.cov[g], labels[g], True])
    live = [q for q in pool if q[4]]
    keep = []
    for lg in (GROUND, OBSTACLE):
        idx = [i for i, q in enumerate(live) if q[3] == lg and q[0] >= min_count]
        keep += sorted(idx, key=lambda i: -live[i][0])[:max_per_label]
    return [live[i] for i in sorted(keep)]


@pytest.mark.parametrize("R", [0.3, 1.0, 2.5])
def test_dfusion_equals_a_naive_reference(R):
    """Bounds, per-label buffers and compaction change nothing: same Gaussians, same order."""
    rng = np.random.default_rng(13)
    sets, labs = [], []
    for c in range(6):  # clusters of overlapping regions, two labels, varied spreads and sizes
        centre = rng.normal(size=4)
        for _ in range(int(rng.integers(3, 9))):
            n_px = int(rng.integers(20, 400))
            X = centre + rng.uniform(0.05, 0.4) * rng.normal(size=(n_px, 4)) @ _spd(rng, 4)
            sets.append(GaussianSet(np.array([n_px], float), X.mean(0)[None], np.cov(X.T, bias=True)[None]))
            labs.append(GROUND if c % 2 else OBSTACLE)
    G, lab = GaussianSet.concat(sets), np.array(labs)
    ref = _naive_dfusion(G, lab, R, 1e-3, 5, 50)
    wm = WorldModel(merge_radius=R, reg=1e-3, max_per_label=5, min_count=50).fit(G, lab)
    assert wm.n_gaussians == len(ref)
    np.testing.assert_array_equal(wm.label_, [q[3] for q in ref])
    np.testing.assert_allclose(wm.count_, [q[0] for q in ref])
    np.testing.assert_allclose(wm.mean_, np.array([q[1] for q in ref]), atol=1e-12)
    np.testing.assert_allclose(wm.cov_, np.array([q[2] for q in ref]), atol=1e-12)
    if R == 1.0:  # partial_fit in two chunks equals the reference run on the chunks in turn
        h = G.n // 2
        wm2 = WorldModel(merge_radius=R, reg=1e-3, max_per_label=50, min_count=0).fit(G.take(np.arange(h)), lab[:h])
        first = _naive_dfusion(G.take(np.arange(h)), lab[:h], R, 1e-3, 50, 0)
        np.testing.assert_allclose(wm2.mean_, np.array([q[1] for q in first]), atol=1e-12)
        assert wm.pruned(2).n_gaussians == 4 and set(wm.pruned(2).count_) <= set(wm.count_)


def test_region_gaussians_and_means_equal_per_region_numpy():
    from mav_ssl.surfaces.features import region_gaussians, region_means

    rng = np.random.default_rng(14)
    feats = rng.normal(size=(20, 30, 5)).astype(np.float32)
    labels = rng.integers(0, 7, (20, 30))
    labels[labels == 3] = 2  # region 3 empty
    mask = rng.random((20, 30)) > 0.3
    cnt, mu, C = region_gaussians(feats, labels, 7, mask=mask)
    cm, mm = region_means(feats, labels, 7)
    for r in range(7):
        X = feats[(labels == r) & mask].astype(np.float64)
        assert cnt[r] == len(X)
        if len(X):
            np.testing.assert_allclose(mu[r], X.mean(0), atol=1e-12)
            np.testing.assert_allclose(C[r], np.cov(X.T, bias=True), atol=1e-10)
        Y = feats[labels == r].astype(np.float64)
        assert cm[r] == len(Y)
        if len(Y):
            np.testing.assert_allclose(mm[r], Y.mean(0), atol=1e-5)
    assert cnt[3] == 0 and np.all(C[3] == 0)
