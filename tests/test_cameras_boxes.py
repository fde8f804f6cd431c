"""Box descriptions (deploy/boxes/*.toml, issue 21): parsed against the one graph, the shipped boxes
together run every stage, a per-camera stage on exactly one box; a wrong file is said with its field."""

from __future__ import annotations

import pytest

from services.launcher.boxes import BOXES_DIR, BoxFileError, check_deployment, load_box, parse_box
from services.launcher.processes import Pipeline, PipelineOptions, expected_instances
from services.launcher.stages import box_of_instance


def test_the_shipped_boxes_run_every_stage_once_per_camera_stage():
    boxes = [load_box(p.stem) for p in sorted(BOXES_DIR.glob("*.toml"))]
    assert {b.name for b in boxes} >= {"sensor", "compute"}
    assert check_deployment(boxes) == []
    sensor, compute = load_box("sensor"), load_box("compute")
    assert sensor.has_camera() and not compute.has_camera()
    assert sensor.local_endpoint() == "tcp/127.0.0.1:7447"
    assert compute.connect and all(ep in sensor.listen for ep in compute.connect)  # linked router-to-router


def test_a_deployment_missing_a_stage_or_doubling_a_camera_stage_is_refused(tmp_path):
    sensor = load_box("sensor")
    only_compute = [load_box("compute")]
    assert any("camera_ingest runs on no box" in p for p in check_deployment(only_compute))
    assert any("once per camera" in p for p in check_deployment([sensor, sensor]))


@pytest.mark.parametrize(
    ("text", "said"),
    [
        ('name = "x"\n[stages]\nrecognitionn = 1\n', "'recognitionn' is not a stage"),
        ('name = "x"\n[stages]\npose_consumer = 2\n', "runs once per camera"),
        ('name = "x"\n[router]\nlisten = ["tcp/10.0.0.1:7447"]\n[stages]\nrecognition = 1\n', "no 127.0.0.1"),
        ('name = "x"\n[router]\nlisten = "tcp/127.0.0.1:7447"\n[stages]\n', "list of tcp/"),
        ('name = "x"\nstage = 1\n', "expected name"),
    ],
)
def test_a_wrong_box_file_names_the_field(tmp_path, text, said):
    p = tmp_path / "x.toml"
    p.write_text(text)
    with pytest.raises(BoxFileError, match=said):
        parse_box(p)


def test_a_box_runs_only_its_stages_with_its_name_in_the_instances(tmp_path):
    compute = load_box("compute")
    opts = PipelineOptions(box="compute", box_stages=dict(compute.stages), log_dir=tmp_path)
    assert expected_instances(opts, local_only=True) == {
        "recognition": 1, "cloud_processing": 1, "grasp_estimation": 1,
    }  # fmt: skip
    # The sensor box waits for at least one live instance of a stage that runs only elsewhere.
    lean = PipelineOptions(
        box="sensor", box_stages={"camera_ingest": 1, "pose_consumer": 1, "arm_controller": 1}
    )
    assert expected_instances(lean)["recognition"] == 1
    assert box_of_instance("recognition", "recognition-compute-0") == "compute"
    assert box_of_instance("recognition", "recognition-0") == ""
    assert box_of_instance("cloud_processing", "cloud_processing-my-box-3") == "my-box"


def test_the_instance_name_carries_the_box(monkeypatch, tmp_path):
    spawned = []
    opts = PipelineOptions(box="compute", box_stages={"recognition": 2}, log_dir=tmp_path)
    pipe = Pipeline(opts)
    monkeypatch.setattr(pipe, "_spawn", lambda args, log_path: spawned.append(args) or None)
    sp = pipe.start_service("recognition", 1)
    assert sp.instance == "recognition-compute-1"
    assert 'common.identity.instance="recognition-compute-1"' in spawned[0]


def test_without_root_the_rig_says_why_and_the_bench_skips_in_one_line(monkeypatch, capsys, tmp_path):
    import argparse

    from services.launcher import netns
    from services.offline.bench import boxes as bench_boxes

    monkeypatch.setattr(netns.os, "geteuid", lambda: 1000)
    reason = netns.why_not()
    assert reason  # no root (or no ip/tc/taskset): one line says which
    monkeypatch.setattr(bench_boxes, "why_not", lambda: reason)
    p = argparse.ArgumentParser()
    bench_boxes.add_arguments(p)
    assert bench_boxes.run(p.parse_args(["--out", str(tmp_path / "b.json")])) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out == [f"bench boxes: skipped: {reason}"]
    assert not (tmp_path / "b.json").exists()


def test_the_failover_window_is_the_lost_frames_span():
    from services.offline.bench.boxes import failover_window

    assert failover_window([], 5.0) == 0.0
    assert failover_window([16, 18, 20], 5.0) == 1.0


def test_the_hop_from_camera_to_recognition_is_read_from_the_trails(tmp_path):
    import json

    from services.offline.bench.trail_tap import hop_figures

    lines = []
    for k in range(8):  # hop 0.1 s + k ms, recognition 0.2 s; the first 5 frames are the warm-up
        cam_pub = 1_000_000_000 * k
        rec_recv = cam_pub + 100_000_000 + k * 1_000_000
        trail = [{"stage": "camera_ingest", "recv_ns": cam_pub, "pub_ns": cam_pub},
                 {"stage": "recognition", "recv_ns": rec_recv, "pub_ns": rec_recv + 200_000_000}]  # fmt: skip
        lines.append(json.dumps({"frame_id": 7 - k, "camera": "cam0", "trail": trail}))
    (tmp_path / "t.jsonl").write_text("\n".join(lines))
    f = hop_figures(tmp_path / "t.jsonl")
    # ids 5..7 are kept: k = 2, 1, 0
    assert f["frames"] == 3 and f["camera_to_recognition_s"]["p50"] == 0.101
    assert f["recognition_s"]["p50"] == 0.2
    assert hop_figures(tmp_path / "none.jsonl")["camera_to_recognition_s"] is None


def test_each_box_maps_onto_the_shipped_systemd_units():
    import re

    from services.launcher.boxes import systemd_units
    from services.runtime.paths import REPO_ROOT

    units_dir = REPO_ROOT / "deploy" / "systemd"
    for p in sorted(BOXES_DIR.glob("*.toml")):
        units = systemd_units(load_box(p.stem))
        assert units[0] == "pomona-router.service"
        for u in units:
            assert (units_dir / re.sub(r"@\d+\.service$", "@.service", u)).is_file(), (p.name, u)
    assert "pomona-arm-controller.service" not in systemd_units(load_box("compute"))
    assert "pomona-recognition@0.service" in systemd_units(load_box("compute"))
