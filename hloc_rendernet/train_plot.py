"""The loss curves of a training stage (:mod:`hloc_rendernet.train`): its log's per-epoch train and validation
losses drawn into a PNG, ``train_losses.png`` beside ``train_log.json``."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

# the curves of plot_losses: (log key, BGR colour, dashed)
LOSS_CURVES = (("train_total", (40, 40, 40), False), ("val_total", (40, 40, 40), True),
               ("train_global", (180, 90, 20), False), ("val_global", (180, 90, 20), True),
               ("train_local", (30, 30, 200), False), ("val_local", (30, 30, 200), True))


REFERENCE_COLOUR = (60, 150, 60)  # the projected descriptors' validation loss (``reference``), dashed


def plot_losses(epochs: list[dict], path: Path, title: str = "losses per epoch", size=(720, 420),
                reference: str | None = None) -> Path:
    """A PNG (W, H = size) of the train and validation losses (total, global, local) over the epochs of a stage's
    log (its ``epochs`` entries); curves absent from the log are left out. reference: the log key of a curve drawn
    beside them (train draws the projected descriptors' validation loss in the local loss's terms: RenderNet_L
    helps where val_local falls below it). Written atomically; returns path."""
    W, H = size
    left, right, top, bottom = 70, 170, 36, 40
    img = np.full((H, W, 3), 255, np.uint8)
    keys = LOSS_CURVES + (((reference, REFERENCE_COLOUR, True),) if reference else ())
    curves = [(k, c, d, np.array([e.get(k, np.nan) for e in epochs], np.float64)) for k, c, d in keys]
    curves = [cv for cv in curves if np.isfinite(cv[3]).any()]
    vals = np.concatenate([v[np.isfinite(v)] for *_, v in curves]) if curves else np.zeros(1)
    lo, hi = float(vals.min()), float(vals.max())
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5, hi + 0.5
    pad = 0.05 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    n = len(epochs)
    x_of = lambda i: int(round(left + (i + 0.5) * (W - left - right) / n))  # noqa: E731
    y_of = lambda v: int(round(top + (hi - v) * (H - top - bottom) / (hi - lo)))  # noqa: E731
    font, black, grey = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0), (200, 200, 200)
    cv2.rectangle(img, (left, top), (W - right, H - bottom), black, 1)
    for t in np.linspace(lo + pad, hi - pad, 5):
        y = y_of(t)
        cv2.line(img, (left, y), (W - right, y), grey, 1)
        cv2.putText(img, f"{t:.3f}", (4, y + 4), font, 0.4, black, 1, cv2.LINE_AA)
    for i in range(0, n, max(1, n // 10)):
        cv2.putText(img, str(int(epochs[i].get("epoch", i)) + 1), (x_of(i) - 4, H - bottom + 16), font, 0.4, black, 1,
                    cv2.LINE_AA)
    cv2.putText(img, "epoch", ((left + W - right) // 2 - 20, H - 8), font, 0.45, black, 1, cv2.LINE_AA)
    cv2.putText(img, title, (left, 22), font, 0.55, black, 1, cv2.LINE_AA)
    for j, (key, colour, dashed, v) in enumerate(curves):
        pts = [(x_of(i), y_of(x)) for i, x in enumerate(v) if np.isfinite(x)]
        for a, b in zip(pts, pts[1:]):
            if dashed:  # every other tenth of the segment
                for t in range(0, 10, 2):
                    p0 = (int(a[0] + (b[0] - a[0]) * t / 10), int(a[1] + (b[1] - a[1]) * t / 10))
                    p1 = (int(a[0] + (b[0] - a[0]) * (t + 1) / 10), int(a[1] + (b[1] - a[1]) * (t + 1) / 10))
                    cv2.line(img, p0, p1, colour, 2, cv2.LINE_AA)
            else:
                cv2.line(img, a, b, colour, 2, cv2.LINE_AA)
        for pt in pts:
            cv2.circle(img, pt, 3, colour, -1, cv2.LINE_AA)
        y = top + 14 + 20 * j
        for x0 in ((W - right + 12, W - right + 20, W - right + 28) if dashed else (W - right + 12,)):
            cv2.line(img, (x0, y - 4), (x0 + (6 if dashed else 24), y - 4), colour, 2, cv2.LINE_AA)
        label = "val_projected" if key == reference else key  # the legend's width
        cv2.putText(img, label, (W - right + 42, y), font, 0.42, black, 1, cv2.LINE_AA)
    ok, data = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError(f"could not encode the loss plot {path}")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data.tobytes())
    tmp.replace(path)
    return path
