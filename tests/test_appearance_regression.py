"""Roughness learners f(q) ≈ ε*: recovery of known weights, equivalence with closed forms and scikit-learn."""
import numpy as np
import pytest
from sklearn.linear_model import Ridge
from threadpoolctl import threadpool_limits
from sklearn.neighbors import KNeighborsRegressor

from mav_ssl.appearance.regression import KNNRoughnessRegressor, LinearRoughnessRegressor, make_regressor


@pytest.fixture(autouse=True)
def _one_blas_thread():
    # 30x30 solves: BLAS threads only add contention on a shared machine
    with threadpool_limits(1):
        yield


def _histograms(rng, n, k=30, n_patches=100):
    """Texton histograms as the dictionary makes them: multinomial counts / n_patches."""
    p = rng.dirichlet(np.full(k, 0.3), size=n)
    return np.stack([rng.multinomial(n_patches, pi) for pi in p]) / n_patches


@pytest.mark.parametrize("solver", ["ridge", "rls"])
def test_learner_recovers_known_linear_weights(solver):
    rng = np.random.default_rng(0)
    Q = _histograms(rng, 1500)
    w_true = rng.uniform(0.05, 2.0, 30)          # ε̂ of a window made of texton k alone
    y = Q @ w_true + 0.01 * rng.standard_normal(len(Q))
    reg = LinearRoughnessRegressor(solver=solver, alpha="gcv" if solver == "ridge" else 1e-6,
                                   forgetting=1.0, buffer_size=2000)
    for i in range(0, len(Q), 10):
        reg.partial_fit(Q[i:i + 10], y[i:i + 10])
    # a histogram sums to 1, so only coef_k + intercept_ is identifiable: the texton weights
    np.testing.assert_allclose(reg.texton_weights(), w_true, atol=0.02)
    np.testing.assert_allclose(reg.predict(Q[:5]), Q[:5] @ w_true, atol=0.01)


def test_ridge_buffer_equals_sklearn_ridge_on_the_last_samples():
    rng = np.random.default_rng(1)
    X = _histograms(rng, 700)
    y = X @ rng.uniform(0, 1, 30) + 0.05 * rng.standard_normal(700)
    reg = LinearRoughnessRegressor(solver="ridge", alpha=0.01, buffer_size=300)
    for i in range(0, 700, 7):
        reg.partial_fit(X[i:i + 7], y[i:i + 7])
    ref = Ridge(alpha=0.01).fit(X[-300:], y[-300:])     # the FIFO keeps the last 300
    np.testing.assert_allclose(reg.coef_, ref.coef_, atol=1e-8)
    assert reg.intercept_ == pytest.approx(ref.intercept_, abs=1e-8)


def test_partial_fits_in_chunks_equal_one_fit():
    rng = np.random.default_rng(2)
    X = _histograms(rng, 400)
    y = X @ rng.uniform(0, 1, 30)
    a = LinearRoughnessRegressor(alpha=0.003, noise_weighting=False).fit(X, y)
    b = LinearRoughnessRegressor(alpha=0.003, noise_weighting=False)
    for i in range(0, 400, 33):
        b.partial_fit(X[i:i + 33], y[i:i + 33])
    np.testing.assert_allclose(a.coef_, b.coef_, atol=1e-10)
    assert a.intercept_ == pytest.approx(b.intercept_, abs=1e-10)


def test_rls_equals_its_closed_form():
    # RLS with γ = 1 and prior P0 = I/α is exactly ridge on z = [q, 1] with every weight penalised by α.
    rng = np.random.default_rng(3)
    X = _histograms(rng, 200, k=10)
    y = X @ rng.uniform(0, 1, 10) + 0.1 * rng.standard_normal(200)
    alpha = 0.5
    reg = LinearRoughnessRegressor(solver="rls", alpha=alpha, forgetting=1.0).fit(X, y)
    Z = np.c_[X, np.ones(len(X))]
    w = np.linalg.solve(Z.T @ Z + alpha * np.eye(11), Z.T @ y)
    np.testing.assert_allclose(np.r_[reg.coef_, reg.intercept_], w, atol=1e-8)


def test_rls_forgetting_tracks_a_change():
    rng = np.random.default_rng(4)
    X = _histograms(rng, 1200, k=10)
    w1, w2 = rng.uniform(0, 1, 10), rng.uniform(1, 2, 10)
    y = np.where(np.arange(1200) < 600, X @ w1, X @ w2)
    reg = LinearRoughnessRegressor(solver="rls", alpha=1e-3, forgetting=0.98).partial_fit(X, y)
    np.testing.assert_allclose(reg.texton_weights(), w2, atol=0.05)


def test_gcv_penalises_noise_more_than_signal():
    rng = np.random.default_rng(5)
    X = _histograms(rng, 500)
    clean = LinearRoughnessRegressor().fit(X, X @ rng.uniform(0, 1, 30))
    noise = LinearRoughnessRegressor().fit(X, rng.standard_normal(500))
    assert clean.alpha_ < 1e-3 < noise.alpha_


@pytest.mark.parametrize("kind", ["linear", "knn"])
def test_prequential_heldout_error_measures_the_noise(kind):
    rng = np.random.default_rng(6)
    X = _histograms(rng, 3000, k=8, n_patches=400)
    sigma = 0.05
    y = X @ rng.uniform(0, 3, 8) + sigma * rng.standard_normal(3000)
    reg = make_regressor(kind, error_window=500)
    reg.partial_fit(X, y)
    # errors are on samples not yet learned: the noise floor, plus a little model error
    assert sigma * 0.9 < reg.heldout_rmse_ < sigma * (1.3 if kind == "linear" else 3.0)
    assert reg.heldout_nrmse_ == pytest.approx(reg.heldout_rmse_ / np.ptp(y), rel=1e-9)


def test_knn_equals_sklearn_on_its_buffer():
    rng = np.random.default_rng(7)
    X = rng.dirichlet(np.ones(30), size=300)   # continuous: no distance ties to break differently
    y = rng.uniform(0, 1, 300)
    reg = KNNRoughnessRegressor(n_neighbors=5, buffer_size=200).partial_fit(X, y)
    Xq = np.r_[rng.dirichlet(np.ones(30), size=20), X[-3:]]          # the last ones sit exactly on stored samples
    for weights in ("distance", "uniform"):
        reg.set_params(weights=weights)
        ref = KNeighborsRegressor(n_neighbors=5, weights=weights).fit(X[-200:], y[-200:])
        np.testing.assert_allclose(reg.predict(Xq), ref.predict(Xq), atol=1e-12)


@pytest.mark.parametrize("reg", [LinearRoughnessRegressor(), LinearRoughnessRegressor(solver="rls"),
                                 KNNRoughnessRegressor()])
def test_save_load_roundtrip(tmp_path, reg):
    rng = np.random.default_rng(8)
    X = _histograms(rng, 300)
    y = X @ rng.uniform(0, 1, 30) + 0.05 * rng.standard_normal(300)
    reg.fit(X[:200], y[:200]).partial_fit(X[200:], y[200:])     # the noise model and weights, too
    path = tmp_path / "r.npz"
    reg.save(path)
    back = type(reg).load(path)
    np.testing.assert_allclose(back.predict(X[:10]), reg.predict(X[:10]), atol=1e-12)
    assert back.heldout_rmse_ == reg.heldout_rmse_
    # and it keeps learning from where it was
    back.partial_fit(X[:5], y[:5])
    reg.partial_fit(X[:5], y[:5])
    np.testing.assert_allclose(back.predict(X[:10]), reg.predict(X[:10]), atol=1e-9)


def test_errors_are_clear():
    with pytest.raises(ValueError, match="not fitted"):
        LinearRoughnessRegressor().predict(np.ones((1, 3)) / 3)
    reg = LinearRoughnessRegressor().fit(np.eye(3), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="features"):
        reg.predict(np.ones((1, 4)))
    with pytest.raises(ValueError, match="non-finite"):
        reg.partial_fit(np.full((1, 3), np.nan), [1.0])
    with pytest.raises(ValueError, match="solver"):
        LinearRoughnessRegressor(solver="lasso").fit(np.eye(3), [1, 2, 3])
    with pytest.raises(ValueError, match="kind"):
        make_regressor("svm")


def _heteroscedastic(rng, n=3000, law="linear"):
    Q = _histograms(rng, n)
    w_true = np.random.default_rng(99).uniform(0.05, 2.0, 30)      # the same truth for every draw
    f = Q @ w_true
    # noise grows with roughness, as ε* does on tall obstacles
    sigma = 0.02 + 0.3 * f if law == "linear" else 0.01 + 0.5 * f ** 2
    return Q, f, f + sigma * rng.standard_normal(n)


def test_noise_model_recovers_the_residual_law_and_the_weighted_solve_is_weighted_ridge():
    rng = np.random.default_rng(9)
    Q, f, y = _heteroscedastic(rng)
    reg = LinearRoughnessRegressor(alpha=1e-3, buffer_size=len(Q)).fit(Q, y)
    a, b, floor, scale = reg.noise_
    # Gaussian noise of std σ has mean |r| = σ·sqrt(2/π)
    k = np.sqrt(2 / np.pi)
    assert a == pytest.approx(0.02 * k, abs=0.01) and b == pytest.approx(0.3 * k, rel=0.1)
    w = reg._bufw[: reg._n_buf]
    assert w.mean() == pytest.approx(1.0, rel=1e-9)
    ref = Ridge(alpha=1e-3).fit(Q, y, sample_weight=w)
    np.testing.assert_allclose(reg.coef_, ref.coef_, atol=1e-8)
    assert reg.intercept_ == pytest.approx(ref.intercept_, abs=1e-8)


@pytest.mark.parametrize("seed", [10, 12])
def test_noise_weighting_is_more_accurate_under_heteroscedastic_noise(seed):
    Q, f, y = _heteroscedastic(np.random.default_rng(seed), law="quadratic")
    Qt, ft, _ = _heteroscedastic(np.random.default_rng(seed + 1), 2000, law="quadratic")
    low = ft < np.quantile(ft, 0.25)             # where the noise is smallest
    err = {}
    for nw in (False, True):
        p = LinearRoughnessRegressor(alpha=1e-3, buffer_size=len(Q), noise_weighting=nw).fit(Q, y).predict(Qt)
        err[nw] = (np.sqrt(np.mean((p[low] - ft[low]) ** 2)), np.sqrt(np.mean((p - ft) ** 2)))
    # weighted least squares is the more efficient estimator here (by 5-12 % with these draws)
    assert err[True][0] < err[False][0] and err[True][1] < err[False][1], err
