"""Drawing a detection over its image: each feature's position, ellipse and id, for a person to check."""

from __future__ import annotations

import numpy as np

from ..targets import CircleGridTarget
from .circles.blobs import (
    normalise_image,
)
from .detection import Detection


def draw_detection(image, detection: Detection | None, target: CircleGridTarget | None = None) -> np.ndarray:
    """A BGR uint8 picture of a detection for a person to check at a glance.

    Every labelled circle gets its fitted ellipse (green), its centre (a red cross) and its id
    (yellow on a dark outline); the rows are joined in id order by lines (blue at row 0 to red at
    the last row) and id 0 is ringed in magenta, so a wrong order stands out.  When the circles
    are small the picture is the board's region, enlarged (integer factor, written in the corner)
    until neighbouring circles are about 48 pixels apart.  No detection: the whole image with
    "no grid" written on it.  Pure: returns the array, writes nothing.
    """
    import cv2

    _, g, _ = normalise_image(image)
    h, w = np.asarray(image).shape[:2]
    base = np.zeros((h, w), np.uint8) if g is None else np.clip(g * 200 + 30, 0, 255).astype(np.uint8)
    if detection is None or len(detection) == 0:
        out = cv2.cvtColor(base, cv2.COLOR_GRAY2BGR)
        cv2.putText(out, "no grid", (20, 50), cv2.FONT_HERSHEY_SIMPLEX, 1.5, (0, 0, 255), 3, cv2.LINE_AA)
        return out
    cols = target.cols if target is not None else int(detection.ids.max()) + 1
    pts = detection.points
    # median distance between neighbours in a row
    lut = {int(i): k for k, i in enumerate(detection.ids)}
    d = [np.linalg.norm(pts[lut[i + 1]] - pts[k]) for i, k in lut.items() if (i + 1) in lut and (i + 1) % cols]
    spacing = float(np.median(d)) if d else 20.0
    scale = int(np.clip(np.ceil(48.0 / max(spacing, 1e-3)), 1, 8))
    x0, y0 = 0, 0
    if scale > 1:
        lo = np.floor(pts.min(0) - 1.2 * spacing).astype(int)
        hi = np.ceil(pts.max(0) + 1.2 * spacing).astype(int)
        x0, y0 = max(lo[0], 0), max(lo[1], 0)
        x1, y1 = min(hi[0], w - 1), min(hi[1], h - 1)
        base = base[y0:y1 + 1, x0:x1 + 1]
        base = cv2.resize(base, (base.shape[1] * scale, base.shape[0] * scale), interpolation=cv2.INTER_LINEAR)
    out = cv2.cvtColor(base, cv2.COLOR_GRAY2BGR)
    sh = 4  # fixed-point bits for sub-pixel drawing
    S = float(1 << sh)

    def pt(p):
        return (int(round(((p[0] - x0 + 0.5) * scale - 0.5) * S)), int(round(((p[1] - y0 + 0.5) * scale - 0.5) * S)))

    rows_all = detection.ids // cols
    nrows = max(int(rows_all.max()) + 1, 1)
    thick = 1 if scale * spacing < 60 else 2
    for r in np.unique(rows_all):
        sel = np.flatnonzero(rows_all == r)
        sel = sel[np.argsort(detection.ids[sel])]
        f = r / max(nrows - 1, 1)
        colour = (int(255 * (1 - f)), 60, int(255 * f))
        for a, b in zip(sel[:-1], sel[1:]):
            cv2.line(out, pt(pts[a]), pt(pts[b]), colour, thick, cv2.LINE_AA, sh)
    font = float(np.clip(scale * spacing / 90.0, 0.4, 1.4))
    for k, (p, i) in enumerate(zip(pts, detection.ids)):
        if detection.ellipses is not None:
            cx, cy, a, b, ang = detection.ellipses[k]
            cv2.ellipse(out, pt((cx, cy)), (int(a * scale * S), int(b * scale * S)), ang, 0, 360, (0, 200, 0), 1,
                        cv2.LINE_AA, sh)
        c = pt(p)
        arm = int(max(3, 0.08 * spacing * scale) * S)
        cv2.line(out, (c[0] - arm, c[1]), (c[0] + arm, c[1]), (0, 0, 255), 1, cv2.LINE_AA, sh)
        cv2.line(out, (c[0], c[1] - arm), (c[0], c[1] + arm), (0, 0, 255), 1, cv2.LINE_AA, sh)
        if i == 0:
            cv2.circle(out, c, int(0.45 * spacing * scale * S), (255, 0, 255), 2, cv2.LINE_AA, sh)
        org = (int(c[0] / S + 0.12 * spacing * scale), int(c[1] / S - 0.12 * spacing * scale))
        cv2.putText(out, str(int(i)), org, cv2.FONT_HERSHEY_SIMPLEX, font, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(out, str(int(i)), org, cv2.FONT_HERSHEY_SIMPLEX, font, (0, 255, 255), 1, cv2.LINE_AA)
    note = f"{len(detection)} circles" + (", bias-corrected" if detection.info.get("bias_corrected") else "")
    lines = [note] + ([f"region from ({x0}, {y0}), enlarged x{scale}"] if scale > 1 else [])
    width = max(cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)[0][0] for t in lines) + 20
    if out.shape[1] < width:
        out = cv2.copyMakeBorder(out, 0, 0, 0, width - out.shape[1], cv2.BORDER_CONSTANT, value=(40, 40, 40))
    for k, text in enumerate(lines):
        org = (10, 20 + 20 * k)
        cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 4, cv2.LINE_AA)
        cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out
