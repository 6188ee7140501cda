"""``eval appearance --quick`` end to end: rendered flights, real flow labels, truth only for scoring."""
import argparse
import json

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

from mav_ssl.eval import appearance as ev


def test_quick_eval_runs_and_appearance_sees_obstacles_in_hover():
    parser = argparse.ArgumentParser()
    ev.add_arguments(parser)
    args = parser.parse_args(["--quick", "--seed", "1"])
    cv2.setNumThreads(1)
    with threadpool_limits(1):
        out = ev.run(args)
    json.dumps(out)                                   # the --json object
    for key in ("nrmse_test", "hover_auc", "map_iou", "nb_error_e1", "nb_error_e2",
                "entropy_mean_e1", "entropy_mean_e2"):
        assert out[key] is not None and np.isfinite(out[key]), key
    assert out["frames"]["trained"] > 300 and out["dictionary"]["frozen"]
    # learned from flow alone, appearance separates obstacle from clear hover spots (chance = 0.5),
    # and the unfamiliar world E2 is flagged as uncertain
    assert out["hover_auc"] > 0.85
    assert out["entropy_mean_e2"] > out["entropy_mean_e1"] + 0.3
    assert 0.0 < out["map_iou"] <= 1.0 and 0.0 <= out["nb_error_e1"] <= 1.0
