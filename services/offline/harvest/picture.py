"""The picture a grower reads: each station from the front, every apple marked by what became of it,
and the run's summary beside them (OpenCV, like services/runtime/plots.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

# BGR colours by outcome (a failed pick's last reason follows "failed_3x:").
OUTCOME_BGR = {
    "picked": (60, 170, 60),
    "failed_3x": (40, 40, 220),
    "blocked": (200, 110, 30),
    "not_detected": (0, 150, 255),
    "not_sent": (180, 80, 180),
    "time": (0, 210, 230),
    "unreachable": (170, 170, 170),
    "not_visible": (225, 225, 225),
}
PANEL_W, PANEL_H, MARGIN = 440, 420, 48
WINDOW_Y_M, Z_LO_M, Z_HI_M = 0.6, 0.5, 1.6  # each panel: the station's y +- 0.6 m, 0.5-1.6 m high
FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX


def _text(img, s: str, xy, scale=0.42, bgr=(0, 0, 0), thick=1) -> None:
    import cv2

    cv2.putText(img, s, (int(xy[0]), int(xy[1])), FONT, scale, bgr, thick, cv2.LINE_AA)


def round_ticks(lo: float, hi: float, step: float = 0.2) -> list[float]:
    """The multiples of ``step`` in [lo, hi] (0.2, 0.4, ...: never 0.3 / 1.1 from a station's offset)."""
    k0, k1 = int(np.ceil(lo / step - 1e-9)), int(np.floor(hi / step + 1e-9))
    return [round(k * step, 6) + 0.0 for k in range(k0, k1 + 1)]


def _panel(row: dict, y0_m: float) -> np.ndarray:
    """One station as seen from the robot (base +y to the left), apples to scale."""
    import cv2

    img = np.full((PANEL_H, PANEL_W, 3), 255, np.uint8)
    w, h = PANEL_W - 2 * MARGIN, PANEL_H - 2 * MARGIN
    px_per_m = min(w / (2 * WINDOW_Y_M), h / (Z_HI_M - Z_LO_M))

    def at(y, z):
        return (MARGIN + (y0_m + WINDOW_Y_M - y) * px_per_m, PANEL_H - MARGIN - (z - Z_LO_M) * px_per_m)

    cv2.rectangle(img, (MARGIN, MARGIN), (PANEL_W - MARGIN, PANEL_H - MARGIN), (0, 0, 0), 1)
    for y in round_ticks(y0_m - WINDOW_Y_M, y0_m + WINDOW_Y_M):
        x, _ = at(y, Z_LO_M)
        cv2.line(img, (int(x), PANEL_H - MARGIN), (int(x), PANEL_H - MARGIN + 5), (0, 0, 0), 1)
        _text(img, f"{y:.1f}", (x - 12, PANEL_H - MARGIN + 18), 0.36)
    for z in np.arange(0.6, Z_HI_M + 1e-9, 0.2):
        _, yy = at(y0_m, z)
        cv2.line(img, (MARGIN - 5, int(yy)), (MARGIN, int(yy)), (0, 0, 0), 1)
        _text(img, f"{z:.1f}", (8, yy + 4), 0.36)
    _text(img, "along the row, y (m)", (PANEL_W / 2 - 60, PANEL_H - 8), 0.38)
    _text(img, "z (m)", (4, MARGIN - 10), 0.38)
    n_picked = sum(1 for a in row.get("apple_outcomes", []) if a[4] == "picked")  # reachable or not
    title = (
        f"station {row['tree']}: {row.get('picked', 0)}/{row['reachable']} reachable picked "
        f"({n_picked} in all), ended by {row.get('ended_by', '?')}"
    )
    _text(img, title, (MARGIN, 22), 0.42, thick=1)
    for _, y, z, r, outcome in sorted(row.get("apple_outcomes", []), key=lambda a: a[4] != "not_visible"):
        if abs(y - y0_m) > WINDOW_Y_M - r or not Z_LO_M + r <= z <= Z_HI_M - r:
            continue  # outside the panel (a neighbouring station's slice): drawn there, never cut
        base = outcome.split(":")[0]
        c = tuple(int(v) for v in at(y, z))
        rad = max(int(r * px_per_m), 2)
        cv2.circle(img, c, rad, OUTCOME_BGR.get(base, (0, 0, 0)), -1, cv2.LINE_AA)
        cv2.circle(img, c, rad, (90, 90, 90), 1, cv2.LINE_AA)
        if ":" in outcome:  # a failure's reason, in short
            _text(img, outcome.split(":")[1][:4], (c[0] - rad, c[1] + 3), 0.28)
    return img


def summary_lines(total: dict) -> list[str]:
    """The run's summary beside the panels (per row on a row run: each apple once)."""
    err = total.get("count_errors", {})
    left = total.get("left_by_reason", {})
    return [
        f"reachable apples picked: {total['picked']}/{total['reachable']} ({total['share_picked']:.0%})",
        f"success per attempt: {total['pick_success_rate']:.0%} of {total['attempts']}",
        f"yield: {total['counted']} counted, {total['countable']} countable",
        f"  error {total['yield_count_error']:.1%} (over {err.get('over', 0)}, under {err.get('under', 0)})",
        "  Stein et al. 1.4 %, MangoYOLO+Kalman 2.6 %",
        f"seconds per fruit (UR timing): {total['seconds_per_fruit']:.1f}",
        f"reachable left: {sum(left.values())}",
        *[f"  {k.replace('_', ' ')}: {v}" for k, v in sorted(left.items()) if v],
        f"failed picks: {sum(total['failed_by_reason'].values())}",
        *[f"  {k}: {v}" for k, v in sorted(total["failed_by_reason"].items())],
    ]


def _legend_and_summary(total: dict, height: int) -> np.ndarray:
    """The legend and the summary, as tall as they need (never cut)."""
    import cv2

    lines = summary_lines(total)
    longest = max(cv2.getTextSize(t, FONT, 0.42, 1)[0][0] for t in lines)
    width = max(360, 10 + longest + 20)  # never cut on the right either
    height = max(height, 30 + 24 * len(OUTCOME_BGR) + 36 + 22 * len(lines) + 10)
    img = np.full((height, width, 3), 255, np.uint8)
    y = 30
    _text(img, "every apple, by what became of it", (10, y), 0.45, thick=1)
    for name, bgr in OUTCOME_BGR.items():
        y += 24
        cv2.circle(img, (22, y - 5), 8, bgr, -1, cv2.LINE_AA)
        cv2.circle(img, (22, y - 5), 8, (90, 90, 90), 1, cv2.LINE_AA)
        _text(img, name.replace("_", " "), (40, y), 0.42)
    y += 36
    for s in lines:
        _text(img, s, (10, y), 0.42)
        y += 22
    return img


def harvest_picture(per_station: list[dict], total: dict, path: Path, spacing_m: float = 0.0) -> None:
    """Panels of up to 4 stations a line, the legend and summary to the right; ``spacing_m``: the
    row's station spacing (0: each station is its own tree, centred on y = 0)."""
    import cv2

    panels = [_panel(r, r["tree"] * spacing_m) for r in per_station]
    cols = min(len(panels), 4) or 1
    rows = [panels[i : i + cols] for i in range(0, len(panels), cols)]
    blank = np.full((PANEL_H, PANEL_W, 3), 255, np.uint8)
    grid = np.vstack([np.hstack(r + [blank] * (cols - len(r))) for r in rows])
    side = _legend_and_summary(total, max(grid.shape[0], 420))
    if side.shape[0] > grid.shape[0]:
        grid = np.vstack([grid, np.full((side.shape[0] - grid.shape[0], grid.shape[1], 3), 255, np.uint8)])
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.hstack([grid, side]))
