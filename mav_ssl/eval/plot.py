"""Small PNG plots drawn with OpenCV (no plotting library needed on the vehicle or in CI)."""
from __future__ import annotations

import cv2
import numpy as np

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_COLOURS_BGR = [(200, 80, 30), (30, 60, 220), (40, 160, 40), (150, 50, 150), (0, 150, 200)]


def _axes(img, box, x_range, y_range, xlabel, ylabel, title, log_y):
    x0, y0, x1, y1 = box
    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    for k in range(6):
        fx = x_range[0] + (x_range[1] - x_range[0]) * k / 5
        px = int(x0 + (x1 - x0) * k / 5)
        cv2.line(img, (px, y1), (px, y1 + 4), (0, 0, 0), 1)
        cv2.putText(img, f"{fx:.3g}", (px - 14, y1 + 18), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        fy = y_range[0] + (y_range[1] - y_range[0]) * k / 5
        py = int(y1 - (y1 - y0) * k / 5)
        label = f"{10 ** fy:.3g}" if log_y else f"{fy:.3g}"
        cv2.line(img, (x0 - 4, py), (x0, py), (0, 0, 0), 1)
        cv2.putText(img, label, (x0 - 48, py + 4), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, xlabel, ((x0 + x1) // 2 - 60, y1 + 38), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, ylabel, (6, y0 - 8), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, title, (x0, 18), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)


def scatter_png(path, series, *, xlabel, ylabel, title="", log_y=False, size=(720, 480)):
    """Write a scatter plot. ``series`` is a list of ``(label, x, y)``; NaNs are skipped."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    box = (70, 40, w - 20, h - 60)
    xs = np.concatenate([np.asarray(x, float) for _, x, _ in series])
    ys = np.concatenate([np.asarray(y, float) for _, _, y in series])
    if log_y:
        ys = np.log10(np.where(ys > 0, ys, np.nan))
    ok = np.isfinite(xs) & np.isfinite(ys)
    if not ok.any():
        raise ValueError("nothing finite to plot")
    xr = (float(xs[ok].min()), float(xs[ok].max()) or 1.0)
    yr = (float(ys[ok].min()), float(ys[ok].max()))
    if yr[1] == yr[0]:
        yr = (yr[0] - 1, yr[1] + 1)
    if xr[1] == xr[0]:
        xr = (xr[0] - 1, xr[1] + 1)
    _axes(img, box, xr, yr, xlabel, ylabel, title, log_y)
    for k, (label, x, y) in enumerate(series):
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        if log_y:
            y = np.log10(np.where(y > 0, y, np.nan))
        good = np.isfinite(x) & np.isfinite(y)
        px = (box[0] + (x[good] - xr[0]) / (xr[1] - xr[0]) * (box[2] - box[0])).astype(int)
        py = (box[3] - (y[good] - yr[0]) / (yr[1] - yr[0]) * (box[3] - box[1])).astype(int)
        colour = _COLOURS_BGR[k % len(_COLOURS_BGR)]
        for u, v in zip(px, py):  # a few thousand points at most: drawing, not the hot path
            cv2.circle(img, (int(u), int(v)), 2, colour, -1, cv2.LINE_AA)
        cv2.putText(img, label, (box[2] - 230, box[1] + 20 + 18 * k), _FONT, 0.45, colour, 1, cv2.LINE_AA)
    if not cv2.imwrite(str(path), img):
        raise ValueError(f"could not write the plot to {path!r}")
