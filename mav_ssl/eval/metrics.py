"""Scores shared by the accuracy suites."""
from __future__ import annotations

import numpy as np


def roc_auc(labels, scores) -> float | None:
    """ROC AUC of ``scores`` for boolean ``labels`` over the finite scores; None when only one class
    (or fewer than two scores) is left, since the AUC is then undefined."""
    from sklearn.metrics import roc_auc_score

    labels = np.asarray(labels, bool)
    scores = np.asarray(scores, float)
    ok = np.isfinite(scores)
    if ok.sum() < 2 or labels[ok].all() or not labels[ok].any():
        return None
    return float(roc_auc_score(labels[ok], scores[ok]))
