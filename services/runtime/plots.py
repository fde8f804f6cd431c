"""Small PNG charts drawn with OpenCV (no plotting library on the harvester box)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

COLOURS_BGR = [(200, 120, 40), (60, 160, 230), (80, 180, 80), (60, 60, 200), (160, 80, 160), (40, 200, 200)]


def bar_chart(
    path: Path,
    title: str,
    labels: list[str],
    series: dict[str, list[float]],
    unit: str,
    line: tuple[str, float] | None = None,
    width: int = 900,
) -> None:
    """Horizontal grouped bars: one group per label, one bar per series; an optional vertical marker line."""
    import cv2

    n_groups, n_series = len(labels), len(series)
    bar_h, gap = 14, 12
    left, right, top = 190, 40, 60
    height = top + n_groups * (n_series * bar_h + gap) + 60
    img = np.full((height, width, 3), 255, np.uint8)
    vmax = max([max(v) for v in series.values() if v] + [line[1] if line else 0.0]) * 1.1 or 1.0
    scale = (width - left - right) / vmax
    cv2.putText(img, title, (10, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.65, (0, 0, 0), 2)
    y = top
    for g, label in enumerate(labels):
        cv2.putText(
            img, label, (10, y + n_series * bar_h // 2 + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1
        )
        for s, values in enumerate(series.values()):
            v = values[g]
            x1 = left + int(v * scale)
            cv2.rectangle(
                img, (left, y), (max(left + 1, x1), y + bar_h - 2), COLOURS_BGR[s % len(COLOURS_BGR)], -1
            )
            cv2.putText(
                img, f"{v:.3g}", (x1 + 4, y + bar_h - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (40, 40, 40), 1
            )
            y += bar_h
        y += gap
    cv2.line(img, (left, top - 5), (left, y), (0, 0, 0), 1)
    for i in range(6):
        v = vmax * i / 5
        x = left + int(v * scale)
        cv2.putText(img, f"{v:.3g}", (x - 10, y + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (80, 80, 80), 1)
    cv2.putText(img, unit, (width - right - 40, y + 40), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    if line:
        x = left + int(line[1] * scale)
        cv2.line(img, (x, top - 10), (x, y), (0, 0, 220), 2)
        cv2.putText(img, line[0], (x + 4, top - 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 220), 1)
    lx = left
    for s, name in enumerate(series):
        cv2.rectangle(img, (lx, 38), (lx + 12, 50), COLOURS_BGR[s % len(COLOURS_BGR)], -1)
        cv2.putText(img, name, (lx + 16, 49), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        lx += 30 + 9 * len(name)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)
