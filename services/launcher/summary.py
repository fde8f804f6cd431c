"""``pomona up``'s summary at the end of a run: per camera its ledger, latencies and counts (the JSON of
``--summary``), and the lines printed."""

from __future__ import annotations

from services.launcher.observer import Observer
from services.runtime.metrics import BUDGET_S

WARMUP_FRAMES = 5


def camera_summary(obs: Observer, camera: str, frames_sent: int | None) -> dict:
    """One camera's figures: its own ledger, latencies and counts."""
    v = obs.view(camera)
    totals = v.ledger.totals()
    return {
        "frames_sent": frames_sent,  # this run's camera lives' own counts (camera/status on the bus)
        "frames_accounted": sum(totals.values()),
        "processed": totals.get("processed", 0),
        "dropped": totals.get("dropped", 0),
        "lost": totals.get("lost", 0),
        "lost_ids": sorted(v.lost_ids),  # the last ones (the Observer's window), each named
        "drops_by_reason": v.ledger.drops_by_reason(),
        "grasps_valid": v.n_grasps,
        "arm": dict(v.arm),
        "e2e_s": obs.e2e_percentiles(camera=camera),
        # The same without the first WARMUP_FRAMES processed frames (model warm-up): benchmarks use it.
        "e2e_after_warmup_s": obs.e2e_percentiles(camera=camera, skip=WARMUP_FRAMES),
        "e2e_window_frames": len(v.e2e_s),
        "over_budget": v.over_budget,
        "fps_processed": round(obs.processed_fps(camera), 3),
        "processed_by": dict(sorted(v.by_instance.items())),  # frames per stage instance (their trails)
        "last_frame_by": dict(sorted(v.last_id_by_instance.items())),  # the newest frame id each took
    }


def summary(
    obs: Observer,
    frames_sent: int | None,
    elapsed_s: float,
    restarts: dict[str, int],
    sent_by_camera: dict[str, int | None] | None = None,
    boxes: dict[str, int] | None = None,
) -> dict:
    """The first camera's figures at the top level (as with one camera), every camera's under
    ``cameras``; with several cameras ``frames_sent`` and the counts at the top are the first camera's."""
    sent_by_camera = sent_by_camera or {obs.camera: frames_sent}
    cams = {c: camera_summary(obs, c, sent_by_camera.get(c)) for c in obs.cameras}
    first = cams[obs.camera]
    return {
        **{k: first[k] for k in ("frames_sent", "frames_accounted", "processed", "dropped", "lost")},
        "drops_by_reason": first["drops_by_reason"],
        "grasps_valid": first["grasps_valid"],
        "arm": first["arm"],
        "e2e_s": first["e2e_s"],
        "e2e_window_frames": first["e2e_window_frames"],
        "over_budget": first["over_budget"],
        "budget_s": BUDGET_S,
        "restarts": restarts,
        "elapsed_s": elapsed_s,
        "cameras": cams,
        "boxes": obs.boxes() if boxes is None else boxes,  # live instances per box at the end
    }


def print_summary(s: dict) -> None:
    print("\n--- pomona summary ---")
    cams = s.get("cameras", {})
    if len(cams) > 1:
        for name, c in cams.items():
            e = c["e2e_s"]
            lat = f"e2e p50 {e['p50']:.3f} s p99 {e['p99']:.3f} s" if e else "e2e -"
            print(
                f"{name}: frames sent {c['frames_sent']}, accounted {c['frames_accounted']}: processed "
                f"{c['processed']}, dropped {c['dropped']}, lost {c['lost']}; {lat}; "
                f"{c['fps_processed']:.2f} frames/s; arm {c['arm'] or 'no picks finished'}"
            )
            for reason, n in sorted(c["drops_by_reason"].items()):
                print(f"  dropped {reason}: {n}")
        if s["restarts"]:
            print("restarts: " + ", ".join(f"{k} {v}" for k, v in sorted(s["restarts"].items())))
        return
    sent = "unknown (the camera could not report)" if s["frames_sent"] is None else s["frames_sent"]
    if s.get("camera_lives_killed"):
        sent = (
            f"{sent} ({s['camera_lives_killed']} camera life killed before its final count: counted from "
            "its last status and the outcomes seen)"
        )
    print(
        f"frames sent {sent}, accounted {s['frames_accounted']}: processed {s['processed']}, "
        f"dropped {s['dropped']}, lost {s['lost']} (no outcome within the deadline)"
    )
    for reason, n in sorted(s["drops_by_reason"].items()):
        print(f"  dropped {reason}: {n}")
    print(f"valid grasp poses {s['grasps_valid']}; arm {s['arm'] or 'no picks finished'}")
    if s["e2e_s"]:
        e = s["e2e_s"]
        print(
            f"capture-to-pose latency p50 {e['p50']:.3f} s, p95 {e['p95']:.3f} s, p99 {e['p99']:.3f} s "
            f"(last {s['e2e_window_frames']} frames); {s['over_budget']} frame(s) over the "
            f"{s['budget_s']} s budget"
        )
    print_stations(s)
    if s["restarts"]:
        print("restarts: " + ", ".join(f"{k} {v}" for k, v in sorted(s["restarts"].items())))


def print_stations(s: dict) -> None:
    """A line per platform station, and the camera's share of a core."""
    for st in s.get("stations") or []:
        lat = (
            f"e2e p50 {st['e2e_p50_s']:.3f} s p99 {st['e2e_p99_s']:.3f} s"
            if st["e2e_p50_s"] is not None
            else "e2e -"
        )
        print(
            f"station {st['station']}: {st['frames']} frames, {st['grasps_per_frame']:.1f} grasps/frame, "
            f"{lat}, picks ok {st['picks_ok']} failed {st['picks_failed']}, "
            f"idle with fruit in reach {st['idle_in_reach_s']:.1f} s"
        )
    if s.get("camera_cpu_share") is not None:
        print(f"camera: {100 * s['camera_cpu_share']:.0f} % of one core")
