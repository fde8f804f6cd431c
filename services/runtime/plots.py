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


def line_panels(
    path: Path,
    title: str,
    x: list[float],
    panels: list[tuple[str, str, dict[str, list[float]]]],
    x_unit: str = "min",
    width: int = 1000,
    panel_h: int = 240,
) -> None:
    """Stacked line charts sharing one x axis: ``panels`` = [(panel title, unit, {series: values})]."""
    import cv2

    left, right, top, gap = 80, 220, 50, 50
    height = top + len(panels) * (panel_h + gap)
    img = np.full((height, width, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, title, (left, 30), font, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    xs = np.asarray(x, float)
    x0, x1 = (float(xs.min()), float(xs.max())) if xs.size else (0.0, 1.0)
    x1 = x1 if x1 > x0 else x0 + 1.0
    plot_w = width - left - right
    for k, (ptitle, unit, series) in enumerate(panels):
        y_top = top + k * (panel_h + gap)
        vals = [v for s in series.values() for v in s if np.isfinite(v)]
        vmin, vmax = (min(vals), max(vals)) if vals else (0.0, 1.0)
        vmin = min(0.0, vmin)
        vmax = vmax * 1.1 if vmax > vmin else vmin + 1.0
        cv2.rectangle(img, (left, y_top), (left + plot_w, y_top + panel_h), (180, 180, 180), 1)
        cv2.putText(img, f"{ptitle} ({unit})", (left, y_top - 8), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        for frac in (0.0, 0.5, 1.0):
            v = vmin + frac * (vmax - vmin)
            y = int(y_top + panel_h - frac * panel_h)
            cv2.putText(img, f"{v:.3g}", (5, y + 4), font, 0.4, (80, 80, 80), 1, cv2.LINE_AA)
        for i, (name, ys) in enumerate(series.items()):
            colour = COLOURS_BGR[i % len(COLOURS_BGR)]
            pts = [
                (
                    int(left + (xv - x0) / (x1 - x0) * plot_w),
                    int(y_top + panel_h - (yv - vmin) / (vmax - vmin) * panel_h),
                )
                for xv, yv in zip(xs, ys)
                if np.isfinite(yv)
            ]
            if len(pts) > 1:
                cv2.polylines(img, [np.array(pts, np.int32)], False, colour, 2, cv2.LINE_AA)
            for p in pts:
                cv2.circle(img, p, 3, colour, -1)
            cv2.putText(
                img, name[:28], (left + plot_w + 10, y_top + 15 + 16 * i), font, 0.42, colour, 1, cv2.LINE_AA
            )
    cv2.putText(img, f"time ({x_unit}) {x0:.1f} .. {x1:.1f}", (left, height - 15), font, 0.45, (0, 0, 0), 1)
    cv2.imwrite(str(path), img)
