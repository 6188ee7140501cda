"""Surfaces: parameter selection on training images, and `mav-ssl eval surfaces --quick` end to end."""
import json
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from mav_ssl.surfaces.gaussians import GaussianSet
from mav_ssl.surfaces.selection import TIE_J, best_within_tie, held_out_classifications, image_counts, summarise
from mav_ssl.surfaces.world_model import GROUND, OBSTACLE


def test_summarise_is_the_per_image_mean_of_the_rates():
    truth = np.zeros((4, 5), bool)
    truth[:, :3] = True  # 12 ground, 8 obstacle pixels
    pred = truth.copy()
    pred[0, 0] = False  # one ground pixel missed
    pred[:2, 4] = True  # two obstacle pixels called ground
    c1 = image_counts(pred, truth)
    assert c1 == (11, 2, 12, 8)
    c2 = image_counts(np.ones((2, 2), bool), np.ones((2, 2), bool))  # no obstacle pixel: no FPR
    s = summarise([c1, c2])
    assert s["tpr"] == pytest.approx((11 / 12 + 1.0) / 2)
    assert s["fpr"] == pytest.approx(2 / 8)  # the image without obstacles is left out of the mean
    assert s["J"] == pytest.approx(s["tpr"] - s["fpr"])
    assert s["tpr_pooled"] == pytest.approx(15 / 16) and s["fpr_pooled"] == pytest.approx(2 / 8)


def test_ties_go_to_the_first_candidate_unless_a_gain_exceeds_the_tolerance():
    assert best_within_tie({"a": 0.5, "b": 0.5 + 0.5 * TIE_J, "c": 0.2}) == "a"
    assert best_within_tie({"a": 0.5, "b": 0.5 + 2 * TIE_J}) == "b"
    assert best_within_tie({(1.0, 64): 0.7, (2.0, 64): 0.7 + 0.1 * TIE_J}, tiebreak=lambda k: k[0]) == (2.0, 64)


def test_held_out_classification_never_uses_the_image_itself():
    """Each image has a unique appearance; resubstitution would put it at distance 0 from its own
    Gaussian, a held-out model cannot."""
    rng = np.random.default_rng(20)
    d, n_img = 3, 6
    frames, labelled = [], []
    for i in range(n_img):
        means = rng.normal(size=(2, d)) * 5 + 10 * i  # far apart per image
        cov = np.broadcast_to(0.01 * np.eye(d), (2, d, d)).copy()
        labelled.append((GaussianSet(np.full(2, 500.0), means, cov), np.array([GROUND, OBSTACLE], np.int8)))
        frames.append(SimpleNamespace(means=means))
    for folds in (2, 3):
        held = held_out_classifications(frames, [None] * n_img, radii=(1.0,), n_folds=folds, labelled=labelled)
        for i, cls in enumerate(held[(1.0, 64)]):
            assert min(cls.d_ground.min(), cls.d_obstacle.min()) > 10.0
    one = held_out_classifications(frames, [None] * n_img, radii=(1.0,), n_folds=1, labelled=labelled)
    assert one[(1.0, 64)][0].d_ground.min() < 1e-6  # one fold: the documented resubstitution


def test_blocked_folds_keep_fold_mates_out_of_each_others_models():
    """Images 2j and 2j+1 show the same thing (e.g. neighbouring views of one place): interleaved
    folds put them in different folds, so each is classified by a model that has seen the other;
    folds given by ``fold_of`` (spatial blocks) keep them together."""
    rng = np.random.default_rng(21)
    d, n_img = 3, 6
    frames, labelled = [], []
    for i in range(n_img):
        means = rng.normal(size=(2, d)) * 0.1 + 10 * (i // 2)
        cov = np.broadcast_to(0.01 * np.eye(d), (2, d, d)).copy()
        labelled.append((GaussianSet(np.full(2, 500.0), means, cov), np.array([GROUND, OBSTACLE], np.int8)))
        frames.append(SimpleNamespace(means=means))
    near = lambda held: [min(c.d_ground.min(), c.d_obstacle.min()) for c in held[(1.0, 64)]]  # noqa: E731
    inter = near(held_out_classifications(frames, [None] * n_img, radii=(1.0,), n_folds=3, labelled=labelled))
    blocked = near(held_out_classifications(frames, [None] * n_img, radii=(1.0,), labelled=labelled, fold_of=[0, 0, 1, 1, 2, 2]))
    # fold-mates differ by ~0.14 (1.4 σ), other places by ~17 (σ = 0.1): ~2 vs ~170 Mahalanobis
    assert max(inter) < 10.0 and min(blocked) > 100.0
    with pytest.raises(ValueError):
        held_out_classifications(frames, [None] * n_img, radii=(1.0,), labelled=labelled, fold_of=[0, 1])


def test_eval_surfaces_quick_end_to_end():
    """The CLI runs the quick suite and its JSON has the structure the report relies on: every
    method's rates on both splits, J = TPR - FPR, the graph cut at or below the Gibbs sampler on
    every image, parameters from the grid, a frame rate. Not the acceptance figures themselves."""
    p = subprocess.run([sys.executable, "-m", "mav_ssl.cli", "eval", "surfaces", "--quick", "--json"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["suite"] == "surfaces" and r["quick"] is True
    grid = r["grid"]
    assert set(r["scenarios"]) == {"landing_field_surfaces", "corridor"}
    for name, s in r["scenarios"].items():
        for meth in ("world_model", "mrf", "mrf_gibbs", "mrf_motion", "self_supervised"):
            for split, n in (("train", r["n_train"]), ("test", r["n_test"])):
                m = s["methods"][meth][split]
                assert m["n_images"] == n
                for k in ("tpr", "fpr", "tpr_pooled", "fpr_pooled"):
                    assert 0.0 <= m[k] <= 1.0, (name, meth, split, k)
                assert m["J"] == pytest.approx(m["tpr"] - m["fpr"])
        g = s["graphcut_vs_gibbs"]
        e_cut, e_gibbs = np.array(g["energy_graphcut"]), np.array(g["energy_gibbs"])
        assert len(e_cut) == len(e_gibbs) == g["n"] == r["n_train"] + r["n_test"]
        assert np.all(e_cut <= e_gibbs + 1e-9 * (1 + np.abs(e_gibbs)))
        assert g["graphcut_above_gibbs"] == 0
        sel = s["selection"]
        assert sel["world_model"]["merge_radius"] in grid["radii"]
        assert sel["mrf"]["beta"] in grid["betas"] and sel["mrf"]["edge_c"] in grid["edge_cs"]
        assert sel["mrf_motion"]["kappa_obstacle"] in grid["kappas_obstacle"]
        assert set(s["acceptance"]) >= {"youden_J_test", "mrf_test_tpr>=0.95_and_fpr<=0.05", "mrf_beats_world_model(J)",
                                        "mrf_motion_beats_mrf(J)", "graphcut_never_above_gibbs"}
        assert 0 <= s["motion_cue"]["accepted"] <= s["motion_cue"]["pairs"] == r["n_train"] + r["n_test"]
    sp = r["speed"]
    assert sp["size"] == [320, 240] and sp["fps"] > 0 and sp["fps_thread_cpu"] > 0 and sp["fps_with_motion"] > 0
    assert r["fps"] == sp["fps"]


def test_seed_summary_counts_and_spreads():
    from mav_ssl.eval.surfaces import _seed_summary

    def run(J, ok):
        acc = {"youden_J_test": dict(zip(("world_model", "mrf", "mrf_motion", "self_supervised"), J)),
               "mrf_test_tpr>=0.95_and_fpr<=0.05": ok, "mrf_beats_world_model(J)": J[1] > J[0]}
        return {"scenarios": {"s": {"acceptance": acc}}}

    runs = {0: run((0.8, 0.85, 0.9, 0.5), False), 1: run((0.8, 0.78, 0.88, 0.6), True), 2: run((0.7, 0.8, 0.79, 0.4), False)}
    tab = _seed_summary(runs)["s"]
    assert tab["acceptance_passed_in"] == {"mrf_test_tpr>=0.95_and_fpr<=0.05": "1/3", "mrf_beats_world_model(J)": "2/3"}
    d = tab["mrf_minus_world_model"]
    assert d["positive_in"] == "2/3" and np.isclose(d["min"], -0.02) and np.isclose(d["max"], 0.1)
    assert np.isclose(tab["mrf_motion_minus_mrf"]["mean"], np.mean([0.05, 0.10, -0.01]))
