"""Naive Bayes over texton histograms, entropy, Otsu thresholds, the unfamiliar-input discount."""
import numpy as np
import pytest
from sklearn.naive_bayes import GaussianNB, MultinomialNB

from mav_ssl.appearance.uncertainty import TextonNaiveBayes, discounted_posterior, entropy_bits, otsu_threshold


def test_entropy_is_maximal_at_equal_posteriors():
    p = np.linspace(0, 1, 1001)
    H = entropy_bits(np.stack([p, 1 - p], axis=1))
    assert H[500] == pytest.approx(1.0)              # p = 0.5: one full bit
    assert np.argmax(H) == 500
    assert H[0] == 0.0 and H[-1] == 0.0               # certainty, 0·log 0 = 0
    np.testing.assert_allclose(H, H[::-1])            # symmetric
    assert np.all(np.diff(H[:501]) > 0)               # rises toward 0.5
    # closed form at one point: H(0.25) = -(.25 log2 .25 + .75 log2 .75)
    assert H[250] == pytest.approx(0.811278124459, abs=1e-12)


def _two_class_histograms(rng, n=400, k=12, n_patches=100):
    p0 = rng.dirichlet(np.ones(k))
    p1 = rng.dirichlet(np.ones(k))
    y = rng.integers(0, 2, n)
    X = np.stack([rng.multinomial(n_patches, p1 if c else p0) for c in y]) / n_patches
    return X, y


def test_multinomial_nb_equals_sklearn():
    rng = np.random.default_rng(0)
    X, y = _two_class_histograms(rng)
    ours = TextonNaiveBayes(kind="multinomial", n_patches=100, alpha=0.5).fit(X, y)
    ref = MultinomialNB(alpha=0.5, fit_prior=False).fit(X * 100, y)
    np.testing.assert_allclose(ours.predict_proba(X[:50]), ref.predict_proba(X[:50] * 100), atol=1e-10)


def test_gaussian_nb_equals_sklearn_and_online_merge_is_exact():
    rng = np.random.default_rng(1)
    X, y = _two_class_histograms(rng)
    ours = TextonNaiveBayes(kind="gaussian", var_smoothing=1e-6).fit(X, y)
    ref = GaussianNB(priors=[0.5, 0.5], var_smoothing=1e-6).fit(X, y)
    np.testing.assert_allclose(ours.predict_proba(X[:50]), ref.predict_proba(X[:50]), atol=1e-9)
    # partial fits in chunks = one fit (Chan's merge of means and variances)
    online = TextonNaiveBayes(kind="gaussian", var_smoothing=1e-6)
    for i in range(0, len(X), 37):
        online.partial_fit(X[i:i + 37], y[i:i + 37])
    np.testing.assert_allclose(online.theta_, ours.theta_, atol=1e-12)
    np.testing.assert_allclose(online.var_, ours.var_, atol=1e-12)


def test_tied_gaussian_nb_in_the_within_class_eigenbasis_is_fishers_lda():
    from sklearn.discriminant_analysis import LinearDiscriminantAnalysis

    rng = np.random.default_rng(5)
    A = rng.normal(size=(5, 5))
    cov = A @ A.T + 0.1 * np.eye(5)                  # strongly correlated features, one covariance
    y = (rng.random(600) < 0.3).astype(int)          # unequal classes
    X = rng.multivariate_normal(np.zeros(5), cov, 600) + np.outer(y, rng.normal(size=5))
    Xc = np.concatenate([X[y == c] - X[y == c].mean(axis=0) for c in (0, 1)])
    _, V = np.linalg.eigh(Xc.T @ Xc / len(Xc))       # uncorrelated within each class in this basis
    lda = LinearDiscriminantAnalysis(solver="lsqr").fit(X, y)
    ours = TextonNaiveBayes(kind="gaussian", var_smoothing=1e-15, tied_variance=True, fit_prior=True).fit(X @ V, y)
    np.testing.assert_allclose(ours.predict_proba(X @ V), lda.predict_proba(X), atol=1e-9)
    # with equal priors (the default) only the offset of the log-odds moves, by the prior's
    eq = TextonNaiveBayes(kind="gaussian", var_smoothing=1e-15, tied_variance=True).fit(X @ V, y)
    lo = lambda P: np.log(P[:, 1] / P[:, 0])
    np.testing.assert_allclose(lo(eq.predict_proba(X @ V)), lo(lda.predict_proba(X)) - np.log(y.mean() / (1 - y.mean())),
                               atol=1e-7)
    # untied, the same features give another (quadratic) classifier
    untied = TextonNaiveBayes(kind="gaussian", var_smoothing=1e-15, fit_prior=True).fit(X @ V, y)
    assert np.abs(untied.predict_proba(X @ V) - lda.predict_proba(X)).max() > 1e-3


def test_fit_prior_uses_the_label_counts():
    rng = np.random.default_rng(2)
    X, y = _two_class_histograms(rng, n=300)
    y[:200] = 0
    a = TextonNaiveBayes(kind="multinomial", fit_prior=True).fit(X, y)
    ref = MultinomialNB(alpha=1.0, fit_prior=True).fit(X * 100, y)
    np.testing.assert_allclose(a.predict_proba(X[:20]), ref.predict_proba(X[:20] * 100), atol=1e-10)


def test_nb_needs_both_classes_and_valid_labels():
    X = np.full((3, 4), 0.25)
    with pytest.raises(ValueError, match="both classes"):
        TextonNaiveBayes().fit(X, [0, 0, 0]).predict_proba(X)
    with pytest.raises(ValueError, match="label"):
        TextonNaiveBayes().fit(X, [0, 1, 2])


def test_save_load(tmp_path):
    rng = np.random.default_rng(3)
    X, y = _two_class_histograms(rng)
    for kind, tied in (("multinomial", False), ("gaussian", False), ("gaussian", True)):
        nb = TextonNaiveBayes(kind=kind, tied_variance=tied).fit(X, y)
        nb.save(tmp_path / f"{kind}{tied}.npz")
        back = TextonNaiveBayes.load(tmp_path / f"{kind}{tied}.npz")
        assert back.tied_variance == tied
        np.testing.assert_allclose(back.predict_proba(X), nb.predict_proba(X))


def test_otsu_splits_two_populations_between_them():
    rng = np.random.default_rng(4)
    low = rng.normal(0.06, 0.01, 2000)
    high = rng.normal(0.6, 0.15, 800)
    t = otsu_threshold(np.r_[low, high])
    assert 0.1 < t < 0.45
    # log: ε*-like values decades apart
    lo, hi = np.exp(rng.normal(np.log(0.05), 0.2, 2000)), np.exp(rng.normal(np.log(1.0), 0.3, 500))
    t = otsu_threshold(np.r_[lo, hi], log=True)
    assert np.mean(lo > t) < 0.01 and np.mean(hi < t) < 0.01     # separates them
    assert otsu_threshold(np.r_[lo, hi]) > t                      # linear Otsu sits higher (skew)
    # weights act like repetitions
    v = np.r_[low[:100], high[:100]]
    w = np.r_[np.full(100, 3.0), np.ones(100)]
    assert otsu_threshold(v, weights=w) == pytest.approx(otsu_threshold(np.r_[low[:100], low[:100], low[:100], high[:100]]), abs=0.02)
    with pytest.raises(ValueError):
        otsu_threshold(np.ones(10))


def test_discounted_posterior_moves_toward_the_prior_only():
    P = np.array([[0.99, 0.01], [0.2, 0.8], [0.5, 0.5]])
    f = np.array([1.0, 0.0, 0.3])
    Q = discounted_posterior(P, f)
    np.testing.assert_allclose(Q[0], P[0])           # fully familiar: unchanged
    np.testing.assert_allclose(Q[1], [0.5, 0.5])     # nothing familiar: the prior
    np.testing.assert_allclose(Q.sum(1), 1.0)
    # arg-max never flips, entropy never falls
    g = np.random.default_rng(5)
    p = g.uniform(0, 1, 500)
    P = np.stack([p, 1 - p], 1)
    Q = discounted_posterior(P, g.uniform(0, 1, 500))
    assert np.all((P[:, 1] > 0.5) == (Q[:, 1] > 0.5) | np.isclose(Q[:, 1], 0.5))
    assert np.all(entropy_bits(Q) >= entropy_bits(P) - 1e-12)


def test_binned_nb_equals_a_histogram_density_reference():
    # prtools' naivebc: per feature and class, a Laplace-smoothed histogram of equal-width bins
    # between the training extremes; the posterior multiplies them (equal priors)
    rng = np.random.default_rng(6)
    X, y = _two_class_histograms(rng, n=300, k=6)
    nb = TextonNaiveBayes(kind="binned", n_bins=8, alpha=1.0).fit(X, y)
    Xq = np.r_[X[:30], [[2.0] * 6, [-1.0] * 6]]               # incl. values beyond the training range
    ref = np.zeros((len(Xq), 2))
    for j in range(X.shape[1]):
        edges = np.linspace(X[:, j].min(), X[:, j].max(), 9)
        for c in (0, 1):
            counts, _ = np.histogram(X[y == c, j], bins=edges)
            p = (counts + 1.0) / (np.sum(y == c) + 8.0)
            b = np.clip(np.searchsorted(edges, Xq[:, j], side="right") - 1, 0, 7)
            ref[:, c] += np.log(p[b])
    ref = np.exp(ref - ref.max(1, keepdims=True))
    ref /= ref.sum(1, keepdims=True)
    np.testing.assert_allclose(nb.predict_proba(Xq), ref, atol=1e-9)
    # online: the first batch fixes the bins, later ones add counts
    online = TextonNaiveBayes(kind="binned", n_bins=8).partial_fit(X[:150], y[:150]).partial_fit(X[150:], y[150:])
    assert online.bin_count_.sum() == X.size


@pytest.mark.parametrize("fit_prior", [False, True])
def test_log_evidence_is_the_equal_prior_mixture_density(fit_prior):
    rng = np.random.default_rng(4)
    X = np.r_[rng.normal(0.2, 0.05, (80, 5)), rng.normal(0.4, 0.08, (40, 5))]
    y = np.r_[np.zeros(80, int), np.ones(40, int)]
    nb = TextonNaiveBayes(kind="gaussian", var_smoothing=0.1, fit_prior=fit_prior).fit(X, y)
    Q = rng.normal(0.3, 0.2, (7, 5))
    proba, ev = nb.proba_and_log_evidence(Q)
    np.testing.assert_allclose(proba, nb.predict_proba(Q), atol=1e-12)
    # closed form: 0.5 N(q | class 0) + 0.5 N(q | class 1), diagonal Gaussians with the smoothed variances
    eps = 0.1 * X.var(axis=0).max()
    dens = []
    for c in (0, 1):
        mu, var = X[y == c].mean(0), X[y == c].var(0) + eps
        dens.append(np.exp(-0.5 * (((Q - mu) ** 2) / var).sum(1)) / np.sqrt(np.prod(2 * np.pi * var)))
    np.testing.assert_allclose(ev, np.log(0.5 * dens[0] + 0.5 * dens[1]), rtol=1e-9)
