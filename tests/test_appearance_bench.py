"""bench_appearance: the stages it reports exist and the fast map beats the paper's procedure."""
from pathlib import Path

import cv2
import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from mav_ssl.bench_appearance import bench_appearance

TEX = Path(__file__).resolve().parents[1] / "mav_ssl" / "sim" / "data" / "textures"


def _frames(n=6):
    grass = cv2.imread(str(TEX / "grass.png"), cv2.IMREAD_COLOR)
    wood = cv2.imread(str(TEX / "table_wood.jpg"), cv2.IMREAD_COLOR)
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        y, x = rng.integers(0, 200), rng.integers(0, 150)
        img = grass[y:y + 240, x:x + 320].copy()
        img[60:160, 100:220] = cv2.resize(wood, (120, 100))
        out.append(img)
    return out


@pytest.mark.parametrize("gray", [False, True])
def test_bench_appearance_reports_the_stages(gray):
    frames = _frames()
    if gray:
        frames = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in frames]
    cv2.setNumThreads(1)
    with threadpool_limits(1):
        out = bench_appearance(frames, max_baseline_frames=2)
    st, base = out["stages_ms"], out["baselines_ms"]
    assert set(st) == {"textons", "map"} and set(base) == {"sliding_window_map"}
    assert all(np.isfinite(v) and v > 0 for v in (*st.values(), *base.values()))
    assert out["appearance"]["color"] == ("gray" if gray else "yuv")
    # the point of the fast map: it labels ~50x fewer patches than the paper's procedure
    assert base["sliding_window_map"] > 5 * st["map"]


def test_bench_appearance_needs_frames():
    with pytest.raises(ValueError, match="frames"):
        bench_appearance(_frames(2))
