"""One station of ``pomona eval harvest``: the real pipeline started against one simulated tree, the
bus listened to until the arm is done with it."""

from __future__ import annotations

import sys
import time

import numpy as np

from services.offline.harvest.log import VISIBLE_FRACTION, Listener, TreeLog
from services.offline.harvest.scoring import score_tree


def _free_metrics_offset() -> int:
    """An offset whose /metrics ports are free and below the kernel's ephemeral range, where a service's
    own Zenoh client socket could take one before its bind."""
    from services.launcher.ports import ephemeral_range, port_free
    from services.launcher.stages import metrics_port, metrics_ports

    lo_eph, _ = ephemeral_range()
    for offset in range(23000, 0, -1000):
        ports = [metrics_port(s, 0, offset) for s in metrics_ports()]
        if max(ports) < lo_eph and all(port_free(p) for p in ports):
            return offset
    raise RuntimeError(f"no free block of /metrics ports below the ephemeral range ({lo_eph})")


def _done(log: TreeLog, lo, hi, quiet_frames: int = 8) -> bool:
    """No reachable visible apple in the last frames' truth, and no pick in flight."""
    with log.lock:
        ids = sorted(log.truths)[-quiet_frames:]
        if len(ids) < quiet_frames:
            return False
        resolved = {s.command_id for _, s in log.statuses}
        if any(c.command_id not in resolved for _, c in log.commands):
            return False
        for fid in ids:
            for a in log.truths[fid].apples:
                p = np.asarray(a.grasp_position_m)
                if (
                    a.visible_fraction >= VISIBLE_FRACTION
                    and not a.angles_clipped
                    and np.all(p >= lo)
                    and np.all(p <= hi)
                ):
                    return False
    return True


def _idle_s(log: TreeLog, t0: float) -> float:
    """Seconds since the last pick command (or the start), 0 while a pick is in flight."""
    with log.lock:
        resolved = {s.command_id for _, s in log.statuses}
        if any(c.command_id not in resolved for _, c in log.commands):
            return 0.0
        last = max([t0] + [t for t, _ in log.commands] + [t for t, _ in log.statuses])
    return time.monotonic() - last


def arm_has_nothing_left(
    log: TreeLog, lo, hi, recent_frames: int = 8, max_attempts: int = 3, no_retry=("no_fruit",)
) -> bool:
    """No fruit the pose consumer could still send: every fruit id of its last frames' tracks inside the
    station's box is picked, given up (``max_attempts`` picks, or one failed by a ``no_retry`` reason, as
    ``pose_consumer.checks``) or named blocked. A fruit tracked but not yet steady keeps it waiting."""
    with log.lock:
        fids = sorted(log.tracks)[-recent_frames:]
        if len(fids) < recent_frames:
            return False
        target_of = {c.command_id: c.target_id for _, c in log.commands}
        outcomes: dict[int, list] = {}
        for _, st in log.statuses:
            if st.command_id in target_of and st.state in ("succeeded", "failed"):
                outcomes.setdefault(target_of[st.command_id], []).append(st)
        blocked = set(log.tracks[fids[-1]].blocked_ids)
        live = {
            f.fruit_id
            for fid in fids
            for f in log.tracks[fid].fruits
            if f.fruit_id
            and np.all(np.asarray(f.position_m) >= lo)
            and np.all(np.asarray(f.position_m) <= hi)
        }
    for fruit_id in live - blocked:
        sts = outcomes.get(fruit_id, [])
        done = any(s.state == "succeeded" for s in sts) or len(sts) >= max_attempts
        if not done and not any(s.reason in no_retry for s in sts):
            return False
    return True


def wait_arm_idle(log: TreeLog, timeout_s: float) -> bool:
    """Wait until no pick command of ``log`` is unresolved -> True, False after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with log.lock:
            resolved = {s.command_id for _, s in log.statuses}
            if all(c.command_id in resolved for _, c in log.commands):
                return True
        time.sleep(0.2)
    return False


def station_options(k: int, args):
    """The pipeline of station ``k``: every service as its own process, the camera in tree mode."""
    from services.launcher.ports import free_port
    from services.launcher.processes import PipelineOptions

    seed = args.seed + k
    opts = PipelineOptions(
        router_port=free_port(),
        metrics_offset=_free_metrics_offset(),
        log_dir=args.log_dir / f"tree{k}",
        sets={
            "camera_ingest": [
                'synthetic.mode="tree"',
                f"synthetic.seed={seed}",
                f"rate_hz={args.rate_hz}",
                # Namespaces without these (the integration test's) get the benchmark frame's small tree.
                f'synthetic.scene="{getattr(args, "scene", "frame")}"',
                f'synthetic.condition="{getattr(args, "condition", "normal")}"',
                *(
                    [f"synthetic.n_apples=[{args.apples[0]}, {args.apples[1]}]"]
                    if getattr(args, "apples", None) and getattr(args, "scene", "frame") == "orchard"
                    else []
                ),
            ],
            "arm_controller": [f"sim.time_scale={args.time_scale}", f"sim.seed={seed}"],
            "pose_consumer": [f"checks.max_age_s={args.max_age_s}"],
        },
    )
    for item in getattr(args, "set", None) or []:
        service, _, assignment = item.partition(".")
        opts.sets.setdefault(service, []).append(assignment)
    return opts


def watch_station(pipe, log: TreeLog, args, lo, hi, desc: str) -> tuple[float, str]:
    """Wait until the station is done -> (seconds it ran, why it ended: ``done``, ``idle`` or ``time``)."""
    from tqdm import tqdm

    t0 = time.monotonic()
    log.t_start = t0
    bar = tqdm(total=int(args.seconds), desc=desc, unit="s", leave=False, disable=not sys.stderr.isatty())
    why = "time"
    while time.monotonic() - t0 < args.seconds:
        time.sleep(1.0)
        bar.update(1)
        with log.lock:
            ok = sum(1 for _, s in log.statuses if s.state == "succeeded")
        bar.set_postfix(frames=len(log.truths), picks=ok)
        dead = pipe.dead()
        if dead:
            raise RuntimeError(
                f"{dead[0].instance} exited with {dead[0].proc.returncode}; see {dead[0].log_path}"
            )
        if time.monotonic() - t0 > 10 and _done(log, lo, hi):
            why = "done"
            break
        idle_s = _idle_s(log, t0)
        if idle_s > args.idle_s:
            why = "idle"  # nothing sent for a while and nothing in flight: the robot is done with this tree
            break
        # Nothing left the arm could be sent: waiting the full --idle-s is waste.
        if idle_s > getattr(args, "idle_grace_s", args.idle_s) and arm_has_nothing_left(log, lo, hi):
            why = "idle"
            break
    bar.close()
    log.t_end = time.monotonic()
    return log.t_end - t0, why


def drain_frames(pipe, obs, log: TreeLog) -> dict:
    """Stop the camera, then let the frames in flight resolve: every frame must be accounted for."""
    cam = next(p for p in pipe.procs if p.service == "camera_ingest")
    cam.proc.terminate()
    cam.proc.wait(10)
    with log.lock:
        last = max(log.truths, default=-1)
    if last >= 0:
        obs.first.ledger.mark_expected(last)
    deadline = time.monotonic() + 20
    lost_ids: list[int] = []
    while obs.first.ledger.pending() and time.monotonic() < deadline:
        lost_ids += [k for o in obs.ledgers.expire() for k in o.last_ids(1000)]
        time.sleep(0.2)
    lost_ids += [k for o in obs.ledgers.expire(final=True) for k in o.last_ids(1000)]
    frames = dict(obs.first.ledger.totals())
    frames["lost_frame_ids"] = sorted(lost_ids)
    frames["published"] = last + 1
    frames["drops_by_reason"] = obs.first.ledger.drops_by_reason()
    return frames


def run_tree(k: int, args, workspace) -> tuple[dict, dict, TreeLog]:
    """Station ``k`` (scene seed ``args.seed + k``) -> (its figures, its frame ledger, its log)."""
    from services.launcher.pipeline import pipeline_running

    seed = args.seed + k
    opts = station_options(k, args)
    lo, hi = np.asarray(workspace.min_xyz_m), np.asarray(workspace.max_xyz_m)
    log = TreeLog()
    with pipeline_running(opts) as (pipe, obs):
        listener = Listener(obs.bus, opts.robot, log)
        pipe.start_camera()
        elapsed_s, why = watch_station(pipe, log, args, lo, hi, f"tree {k} (seed {seed})")
        frames = drain_frames(pipe, obs, log)
        listener.close()
    row = score_tree(log, lo, hi, elapsed_s, why)
    row["tree"] = k
    row["seed"] = seed
    return row, frames, log
