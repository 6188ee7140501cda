"""Development experiments behind docs/surfaces.md, "Operating point and the motion weight".

Not part of the package or the test suite; reproduces the design measurements on the training
images' cross-validation and on *development* seeds (1-5; seed 0 is the reported one: its test
figures are printed by nothing here). Rendered pairs and described frames are cached in --cache.

    python docs/surfaces_dev_operating_point.py oracle  --seeds 1 2          # superpixel-oracle rates
    python docs/surfaces_dev_operating_point.py calib   --scenario corridor --seeds 1 2
    python docs/surfaces_dev_operating_point.py bias    --seeds 1 2 3 4 5 --seg-scale 40
    python docs/surfaces_dev_operating_point.py wm-bias --seeds 1 2
    python docs/surfaces_dev_operating_point.py seg     --seeds 1 2 3 4          # EGBIS resolution and k
    python docs/surfaces_dev_operating_point.py bank    --seeds 1 2 3 4 --seg-scale 40   # metric Gabor bank
    python docs/surfaces_dev_operating_point.py cap     --seeds 1 2 3 4 --seg-scale 40   # world-model size
    python docs/surfaces_dev_operating_point.py seen    --seeds 1 2 3 4 --seg-scale 40   # "seen environment"
    python docs/surfaces_dev_operating_point.py views   --seeds 1 --seg-scale 40         # errors per test view

``calib``: Platt calibration of π λ on the CV folds (with and without class balance), the MRF on
the calibrated field, and the learnt motion ratio added at weight 1. ``bias``: the MRF's (β, c, b)
chosen by several criteria (J; TPR - w FPR, w = 2, 3; "np": max TPR subject to CV FPR <= 0.05),
with the motion ratio at weight 1 on top. ``wm-bias``: the world model with its own CV bias.
``seg``, ``bank``, ``cap``: segmentation, Gabor bank and world-model size variants, each with the
MRF's (β, c, b) chosen by CV J (area weighting) and the motion ratio at weight 1. ``seen``: new
views of the training half (the paper's "seen environment") against the test half. ``views``:
each test view's share of the FPR and TPR means.
"""
import argparse
import os
import pickle
import sys
from dataclasses import replace

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

from mav_ssl.eval.surfaces import make_pairs, motion_for_pair
from mav_ssl.surfaces.features import GaborBank, region_means
from mav_ssl.surfaces.gaussians import GaussianSet
from mav_ssl.surfaces.motion_model import MotionLikelihood, region_truth
from mav_ssl.surfaces.mrf import MRFProblem, solve_graphcut
from mav_ssl.surfaces.pipeline import SurfaceParams, describe, labelled_gaussians
from mav_ssl.surfaces.selection import _fold_motion_models, _folds, held_out_classifications, image_counts, summarise
from mav_ssl.surfaces.superpixels import relabel_compact, segment
from mav_ssl.surfaces.world_model import WorldModel

BETAS = (0.0625, 0.125, 0.25, 0.5, 1.0, 2.0, 4.0)
CS = (0.0, 0.025, 0.05, 0.1, 0.2, 0.4)
BIASES = (0.0, 0.125, 0.25, 0.5, 1.0)
CACHE = "/tmp/surfaces_dev"


def pairs(scn, seed):
    fn = f"{CACHE}/pairs_{scn}_{seed}.pkl"
    if os.path.exists(fn):
        return pickle.load(open(fn, "rb"))
    cam, plane, tr = make_pairs(scn, "train", 25, seed)
    _, _, te = make_pairs(scn, "test", 25, seed)
    pickle.dump((cam, plane, tr, te), open(fn, "wb"))
    return cam, plane, tr, te


def _bank_features(q, bank, seed, split, i, pixel):
    """Features of a pair's frame 0 with the Gabor bank ``bank``: "metric" (wavelengths λ·h_ref/h
    from a rangefinder height with 3 % noise, h_ref = 6.4 m, ≥ 2 px) or "dual" (the package's
    features ``pixel`` and the metric bank's Gabor planes, 43 features)."""
    from mav_ssl.surfaces.features import pixel_features

    h = -q.c_ned0[2] * (1.0 + 0.03 * np.random.default_rng([seed, split, i, 7]).standard_normal())
    metric = GaborBank(wavelengths_px=tuple(max(2.0, lam * 6.4 / h) for lam in GaborBank().wavelengths_px))
    steer = (lambda b: b.steered(q.north_deg0)) if q.north_deg0 is not None else (lambda b: b)
    fm = pixel_features(q.image0, steer(metric))
    return fm if bank == "metric" else np.concatenate([pixel, fm[..., 3:]], axis=2)


def motion_source(scn):
    return "odometry" if scn == "corridor" else "flowfit"


def describe_pairs(scn, ps, cam, plane, p, seed, split, bank="pixel"):
    """(frames, motion cues, masks) of pairs ``ps`` under SurfaceParams ``p``; ``split`` numbers the
    RANSAC seeds (seed, split, i) as the eval does (0 train, 1 test)."""
    fr = [describe(q.image0, p, GaborBank(), q.north_deg0) for q in ps]
    if bank != "pixel":
        fr = [replace(f, features=F, means=region_means(F, f.superpixels.labels, f.superpixels.n)[1])
              for i, (f, q) in enumerate(zip(fr, ps)) for F in [_bank_features(q, bank, seed, split, i, f.features)]]
    cues = [motion_for_pair(q, cam, plane, f.superpixels.labels, f.superpixels.n, motion_source(scn), rng=(seed, split, i))[0]
            for i, (q, f) in enumerate(zip(ps, fr))]
    return fr, cues, [q.ground0 for q in ps]


def frames(scn, seed, k, ds=3, bank="pixel"):
    """Described frames, motion cues and masks of both splits; ``ds``: EGBIS downsampling,
    ``bank``: see ``_bank_features``."""
    tag = "" if (ds, bank) == (3, "pixel") else f"_ds{ds}_{bank}"
    fn = f"{CACHE}/frames_{scn}_{seed}_k{k:g}{tag}.pkl"
    if os.path.exists(fn):
        return pickle.load(open(fn, "rb"))
    cam, plane, tr, te = pairs(scn, seed)
    p = SurfaceParams(seg_scale=float(k), seg_downsample=int(ds))
    out = {"train": describe_pairs(scn, tr, cam, plane, p, seed, 0, bank), "test": describe_pairs(scn, te, cam, plane, p, seed, 1, bank)}
    pickle.dump(out, open(fn, "wb"))
    return out


def score(cls, cap=20.0):
    return np.minimum(cls.confidence, cap) * cls.label


def problem(f, s, beta, c, bias=0.0, cal=None, motion=None, mm=None, km=0.0):
    h = s.copy() if cal is None else 0.5 * (cal[0] * s + cal[1])
    h = h - bias
    if motion is not None and motion.valid and mm is not None and km:
        h = h + 0.5 * km * mm.log_ratio(motion.agreement, motion.inconsistent)
    w = beta * np.exp(-c * f.edge_strength)
    h = h * (f.counts / max(f.counts.mean(), 1.0))
    bc = f.graph.boundary_count
    return MRFProblem(h, f.graph.edges, w * (bc / max(bc.mean(), 1.0)))


def rates(frs, ss, masks, beta, c, bias=0.0, cal=None, mot=None, mms=None, km=0.0):
    cnt = []
    for i, (f, s, m) in enumerate(zip(frs, ss, masks)):
        cc = cal[i] if isinstance(cal, list) else cal
        y = solve_graphcut(problem(f, s, beta, c, bias, cc, None if mot is None else mot[i], None if mms is None else mms[i], km))
        cnt.append(image_counts((y == 1)[f.superpixels.labels], m))
    return summarise(cnt)


def wm_rates(frs, ss, masks, bias=0.0):
    """Rates of the world model alone (a region is ground where its field π λ exceeds ``bias``)."""
    return summarise([image_counts(((s - bias) > 0)[f.superpixels.labels], m) for f, s, m in zip(frs, ss, masks)])


def setup(scn, seed, k, ds=3, bank="pixel", R=1.0, cap=64):
    d = frames(scn, seed, k, ds, bank)
    fr, cues, masks = d["train"]
    fte, cte, mte = d["test"]
    lab = [labelled_gaussians(f, m) for f, m in zip(fr, masks)]
    held = held_out_classifications(fr, masks, (R,), labelled=lab, caps=(cap,))[(float(R), int(cap))]
    ss = [score(cl) for cl in held]
    folds = _folds(len(fr), 3)
    mm_f = _fold_motion_models(fr, masks, cues, 3, None)
    mm_all = MotionLikelihood().fit_frames(fr, masks, cues)
    wm = WorldModel(merge_radius=R, max_per_label=cap).fit(GaussianSet.concat([g for g, _ in lab]), np.concatenate([l for _, l in lab]))
    ste = [score(wm.classify(f.means)) for f in fte]
    return dict(fr=fr, cues=cues, masks=masks, ss=ss, mm_f=mm_f, fte=fte, cte=cte, mte=mte, ste=ste, mm_all=mm_all, folds=folds,
                wm=wm, k=k, ds=ds, bank=bank)


def fmt(s):
    return f"{s['tpr']:.3f}/{s['fpr']:.3f}/{s['J']:.4f}"


def crit(s, w):
    if w == "np":
        return s["tpr"] if s["fpr"] <= 0.05 else -s["fpr"]
    return s["tpr"] - w * s["fpr"]


def first_best(vals):
    top = max(vals.values())
    return [k for k in vals if vals[k] >= top - 1e-3][0]


def platt(frs, ss, masks, idx, balanced):
    from sklearn.linear_model import LogisticRegression

    X, Y = [], []
    for i in idx:
        g, pure = region_truth(frs[i].superpixels.labels, masks[i], frs[i].superpixels.n)
        X.append(ss[i][pure])
        Y.append(g[pure])
    lr = LogisticRegression(C=1e6, class_weight="balanced" if balanced else None).fit(np.concatenate(X)[:, None], np.concatenate(Y))
    return float(lr.coef_[0, 0]), float(lr.intercept_[0])


def cmd_calib(scn, seed, k):
    e = setup(scn, seed, k)
    for balanced in (False, True):
        cal_f = [None] * 25
        for j, hi in enumerate(e["folds"]):
            rest = [i for f in e["folds"][:j] + e["folds"][j + 1:] for i in f]
            ab = platt(e["fr"], e["ss"], e["masks"], rest, balanced)
            for i in hi:
                cal_f[i] = ab
        cal_all = platt(e["fr"], e["ss"], e["masks"], range(25), balanced)
        print(f"{scn} s{seed} k{k:g} Platt{' balanced' if balanced else ''}: slope {cal_all[0]:.3f}, intercept {cal_all[1]:.3f}")
        for name, cv_cal, te_cal in (("raw", None, None), ("calibrated", cal_f, cal_all)):
            sc = {(b, c): rates(e["fr"], e["ss"], e["masks"], b, c, cal=cv_cal)["J"] for b in BETAS for c in CS}
            b, c = first_best(sc)
            cvm = rates(e["fr"], e["ss"], e["masks"], b, c, cal=cv_cal, mot=e["cues"], mms=e["mm_f"], km=1.0)
            te = rates(e["fte"], e["ste"], e["mte"], b, c, cal=te_cal)
            tm = rates(e["fte"], e["ste"], e["mte"], b, c, cal=te_cal, mot=e["cte"], mms=[e["mm_all"]] * 25, km=1.0)
            print(f"  {name:10s} beta={b:g} c={c:g}: CV J mrf {sc[(b, c)]:.4f}, +motion(k=1) {cvm['J']:.4f} | "
                  f"dev test mrf {fmt(te)}, +motion {fmt(tm)}", flush=True)


def cmd_bias(scn, seed, k, biases=BIASES):
    e = setup(scn, seed, k)
    sc = {(b, c, bi): rates(e["fr"], e["ss"], e["masks"], b, c, bi) for b in BETAS for c in CS for bi in biases}
    for w in (1.0, 2.0, 3.0, "np"):
        b, c, bi = first_best({kk: crit(v, w) for kk, v in sc.items()})
        cvm = rates(e["fr"], e["ss"], e["masks"], b, c, bi, mot=e["cues"], mms=e["mm_f"], km=1.0)
        te = rates(e["fte"], e["ste"], e["mte"], b, c, bi)
        tm = rates(e["fte"], e["ste"], e["mte"], b, c, bi, mot=e["cte"], mms=[e["mm_all"]] * 25, km=1.0)
        print(f"{scn} s{seed} k{k:g} criterion {w}: beta={b:g} c={c:g} b={bi:g} CV mrf {fmt(sc[(b, c, bi)])} +motion {fmt(cvm)} | "
              f"dev test mrf {fmt(te)} +motion {fmt(tm)}", flush=True)


def cmd_wm_bias(scn, seed, k):
    e = setup(scn, seed, k)

    sc = {b: wm_rates(e["fr"], e["ss"], e["masks"], b)["J"] for b in BIASES}
    b = first_best(sc)
    print(f"{scn} s{seed} k{k:g} world model: CV J by b {sc}, chosen b={b:g}; dev test b=0 {fmt(wm_rates(e['fte'], e['ste'], e['mte']))}, "
          f"b={b:g} {fmt(wm_rates(e['fte'], e['ste'], e['mte'], b))}", flush=True)


def _oracle_rates(labels, masks):
    """Rates of the superpixel oracle: every region given its true majority label."""
    cnt = []
    for lab, m in zip(labels, masks):
        n = lab.max() + 1
        frac = np.bincount(lab.ravel(), weights=m.ravel(), minlength=n) / np.maximum(np.bincount(lab.ravel(), minlength=n), 1)
        cnt.append(image_counts((frac >= 0.5)[lab], m))
    return summarise(cnt)


def cmd_oracle(scn, seed):
    def grid(lab, cell):
        H, W = lab.shape
        yy, xx = np.mgrid[0:H, 0:W]
        return relabel_compact(lab.astype(np.int64) * 10000 + (yy // cell) * ((W + cell - 1) // cell) + xx // cell)[0]

    variants = {"k70": lambda im: segment(im, 70, 0.5, 40, 3).labels, "k40": lambda im: segment(im, 40, 0.5, 40, 3).labels,
                "k70 + 64 px cells": lambda im: grid(segment(im, 70, 0.5, 40, 3).labels, 64),
                "k70 + 48 px cells": lambda im: grid(segment(im, 70, 0.5, 40, 3).labels, 48)}
    _, _, tr, te = pairs(scn, seed)
    for name, fn in variants.items():
        row = []
        for split, ps in (("train", tr),) + ((("test", te),) if seed != 0 else ()):
            s = _oracle_rates([relabel_compact(fn(q.image0))[0] for q in ps], [q.ground0 for q in ps])
            row.append(f"{split} TPR {s['tpr']:.3f} FPR {s['fpr']:.3f}")
        print(f"{scn} s{seed} {name:18s} oracle: " + "; ".join(row), flush=True)


def _chosen(e):
    """The MRF's (β, c, b) by CV J on the training images, as the eval chooses them (area weighting)."""
    sc = {(b, c, bi): rates(e["fr"], e["ss"], e["masks"], b, c, bi) for b in BETAS for c in CS for bi in BIASES}
    b, c, bi = first_best({kk: v["J"] for kk, v in sc.items()})
    return (b, c, bi), sc[(b, c, bi)]


def _report(name, e):
    (b, c, bi), cv = _chosen(e)
    wm = wm_rates(e["fte"], e["ste"], e["mte"])
    te = rates(e["fte"], e["ste"], e["mte"], b, c, bi)
    tm = rates(e["fte"], e["ste"], e["mte"], b, c, bi, mot=e["cte"], mms=[e["mm_all"]] * 25, km=1.0)
    regions = np.mean([f.superpixels.n for f in e["fte"]])
    print(f"{name}: {regions:.0f} regions, oracle dev test {fmt(_oracle_rates([f.superpixels.labels for f in e['fte']], e['mte']))}; beta={b:g} c={c:g} b={bi:g} "
          f"CV mrf {fmt(cv)} | dev test world model {fmt(wm)}, mrf {fmt(te)}, +motion {fmt(tm)}", flush=True)


def cmd_seg(scn, seed):
    """Segmentation resolution and scale: EGBIS at 1/3 (the package) or 1/2, k ∈ {25, 40, 70, 100}."""
    for ds, k in ((3, 40), (3, 25), (2, 40), (2, 70), (2, 100)):
        _report(f"{scn} s{seed} EGBIS 1/{ds} k{k}", setup(scn, seed, k, ds=ds))


def cmd_bank(scn, seed, k):
    """Gabor bank in pixels (the package), in metres on the ground (λ·h_ref/h), or both."""
    for bank in ("pixel", "metric", "dual"):
        _report(f"{scn} s{seed} k{k:g} bank {bank}", setup(scn, seed, k, bank=bank))


def cmd_cap(scn, seed, k):
    """World-model size: merge radius R and Gaussians kept per label."""
    for R, cap in ((1.0, 32), (1.0, 64), (1.0, 128), (1.0, 256), (0.5, 64), (0.5, 256)):
        _report(f"{scn} s{seed} k{k:g} R={R:g} cap={cap}", setup(scn, seed, k, R=R, cap=cap))


def cmd_seen(scn, seed, k):
    """The paper's "seen environment": 25 new views of the *training* half (poses of seed + 100),
    classified by the world model and MRF of the seed's training images, against the test half."""
    e = setup(scn, seed, k)
    (b, c, bi), cv = _chosen(e)
    cam, plane, ps = make_pairs(scn, "train", 25, seed + 100)
    fr, cues, masks = describe_pairs(scn, ps, cam, plane, SurfaceParams(seg_scale=float(k)), seed, 2)
    ss = [score(e["wm"].classify(f.means)) for f in fr]
    wm = wm_rates(fr, ss, masks)
    m = rates(fr, ss, masks, b, c, bi)
    mm = rates(fr, ss, masks, b, c, bi, mot=cues, mms=[e["mm_all"]] * 25, km=1.0)
    te = rates(e["fte"], e["ste"], e["mte"], b, c, bi)
    print(f"{scn} s{seed} k{k:g} beta={b:g} c={c:g} b={bi:g}: CV mrf {fmt(cv)} | seen places: world model {fmt(wm)}, mrf {fmt(m)}, "
          f"+motion {fmt(mm)} | dev test (unseen half) mrf {fmt(te)}", flush=True)


def cmd_views(scn, seed, k):
    """Per test view: obstacle pixels, the share of them called ground (FPR) and of ground called
    obstacle (1 - TPR), for the MRF with (β, c, b) by CV J; worst FPR first."""
    e = setup(scn, seed, k)
    (b, c, bi), _ = _chosen(e)
    _, _, _, te = pairs(scn, seed)
    rows = []
    for i, (f, s_, m, q) in enumerate(zip(e["fte"], e["ste"], e["mte"], te)):
        g = (solve_graphcut(problem(f, s_, b, c, bi)) == 1)[f.superpixels.labels]
        rows.append((i, int((~m).sum()), (g & ~m).sum() / max((~m).sum(), 1), (~g & m).sum() / max(m.sum(), 1), -q.c_ned0[2]))
    print(f"{scn} s{seed} k{k:g} beta={b:g} c={c:g} b={bi:g}: per view (FPR and 1 - TPR each carry 1/{len(rows)} of the mean)")
    for r in sorted(rows, key=lambda r: -r[2]):
        print("  view %2d  obstacle px %6d  FPR %.3f  1-TPR %.3f  height %.1f m" % r, flush=True)


COMMANDS = {"oracle": cmd_oracle, "calib": cmd_calib, "bias": cmd_bias, "wm-bias": cmd_wm_bias, "seg": cmd_seg,
            "bank": cmd_bank, "cap": cmd_cap, "seen": cmd_seen, "views": cmd_views}


def main():
    global CACHE
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=tuple(COMMANDS))
    ap.add_argument("--scenario", default="landing_field_surfaces")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--seg-scale", type=float, default=70.0)
    ap.add_argument("--cache", default=CACHE)
    a = ap.parse_args()
    CACHE = a.cache
    os.makedirs(CACHE, exist_ok=True)
    cv2.setNumThreads(1)
    with threadpool_limits(1):
        for seed in a.seeds:
            if a.what in ("oracle", "seg"):  # these choose their own segmentations
                COMMANDS[a.what](a.scenario, seed)
            else:
                COMMANDS[a.what](a.scenario, seed, a.seg_scale)


if __name__ == "__main__":
    sys.exit(main())
