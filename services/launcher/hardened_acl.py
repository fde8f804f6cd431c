"""Write the per-camera part of the hardened access control: one pose consumer and arm controller per camera.

Zenoh's access control cannot template a rule by the certificate's name, so per-arm authority (pose
consumer N may put only arm N's command and heartbeat keys, arm controller N only arm N's status) needs
one rule set per camera. This command writes it for the cameras it is given:

- in ``router.json5`` and ``router-remote.json5`` (their shared ``access_control`` block), the text
  between each ``// BEGIN per-camera <part>`` and ``// END per-camera <part>`` line (rules, subjects,
  policies);
- ``pose_consumer.<camera>.json5`` and ``arm_controller.<camera>.json5``, each service's session config
  with its own certificate (``/etc/pomona/tls/<service>.<camera>.crt``, common name
  ``<service>.<camera>``: camera names are ``[A-Za-z0-9_-]``, so the dot cannot be part of one).

Issue the matching certificates with ``CAMERAS="cam0 cam1" make-certs.sh``. The shipped files are this
command's output for ``--cameras cam0`` (tests/deploy/test_zenoh_acl.py checks it):

    pomona hardened-acl --cameras cam0 cam1 --dir /etc/pomona/zenoh/hardened
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from proto.v1 import keys
from services.runtime.bounds import valid_name

HARDENED_DIR = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "hardened"
ROUTERS = ("router.json5", "router-remote.json5")
# The services that exist once per camera/arm pair; every other service's certificate is shared.
PER_CAMERA = ("pose_consumer", "arm_controller")
PARTS = ("rules", "subjects", "policies")
_REGION = re.compile(
    r"^(?P<indent>[ \t]*)// BEGIN per-camera (?P<part>\w+)[^\n]*\n.*?^[ \t]*// END per-camera (?P=part)[^\n]*$",
    re.MULTILINE | re.DOTALL,
)

_SESSION = """\
// Zenoh session of the {service} of camera {camera} (its camera/arm pair), on a hardened box: TLS to the
// router with this node's own certificate (common name "{service}.{camera}"; the router's access control
// keys on it). Written by `pomona hardened-acl --cameras ...`; make-certs.sh issues the certificate.
// Use it with `--set common.bus.config_file="/etc/pomona/zenoh/hardened/{service}.{camera}.json5"`.
{{
  mode: "client",
  connect: {{
    endpoints: ["tls/localhost:7447"],
  }},
  listen: {{ endpoints: [] }},
  scouting: {{ multicast: {{ enabled: false }} }},
  transport: {{
    link: {{
      // TLS only: plain tcp/udp links are neither opened nor accepted.
      protocols: ["tls"],
      tx: {{ lease: 1000 }},
      tls: {{
        root_ca_certificate: "/etc/pomona/tls/ca.crt",
        connect_private_key: "/etc/pomona/tls/{service}.{camera}.key",
        connect_certificate: "/etc/pomona/tls/{service}.{camera}.crt",
        enable_mtls: true,
        verify_name_on_connect: true,
        close_link_on_expiration: true,
      }},
    }},
  }},
}}
"""


def common_name(service: str, camera: str) -> str:
    """The certificate common name (and file stem) of ``service`` for ``camera``."""
    return f"{service}.{camera}"


def subject_id(service: str, camera: str) -> str:
    return f"{service}_{camera}"


def _rule(rule_id: str, key_expr: str) -> str:
    return (
        f'{{ id: "{rule_id}", flows: ["ingress"], permission: "allow", messages: ["put"],\n'
        f'  key_exprs: ["{key_expr}"] }},'
    )


def part_lines(part: str, cameras: list[str]) -> list[str]:
    """The json5 lines of one region (without indentation) for ``cameras``."""
    out: list[str] = []
    for cam in cameras:
        if part == "rules":
            out.append(
                f"// Camera {cam}'s pose consumer: its arm's commands, deadman heartbeats (the exact key,"
            )
            out.append(
                "// never the operator's re-arm key below it) and fruit tracks; its arm controller: status."
            )
            for rule_id, key_expr in (
                (f"put_arm_command_{cam}", keys.ARM_COMMAND.any_key("*", cam)),
                (f"put_arm_heartbeat_{cam}", keys.ARM_HEARTBEAT.key("*", cam)),
                (f"put_fruit_tracks_{cam}", keys.FRUIT_TRACKS.any_key("*", cam)),
                (f"put_arm_status_{cam}", keys.ARM_STATUS.any_key("*", cam)),
            ):
                out.extend(_rule(rule_id, key_expr).split("\n"))
        elif part == "subjects":
            for service in PER_CAMERA:
                out.append(
                    f'{{ id: "{subject_id(service, cam)}", cert_common_names: ["{common_name(service, cam)}"] }},'
                )
        else:
            rules = f'"put_arm_command_{cam}", "put_arm_heartbeat_{cam}", "put_fruit_tracks_{cam}"'
            out.append(f'{{ rules: [{rules}, "alive_pose_consumer"], subjects: ["pose_consumer_{cam}"] }},')
            out.append(
                f'{{ rules: ["put_arm_status_{cam}", "alive_arm_controller"], subjects: ["arm_controller_{cam}"] }},'
            )
    return out


def render_router(text: str, cameras: list[str]) -> str:
    """``text`` (a hardened router config) with its per-camera regions written for ``cameras``."""
    found: list[str] = []

    def fill(match: re.Match) -> str:
        indent, part = match["indent"], match["part"]
        if part not in PARTS:
            raise ValueError(f"unknown per-camera region {part!r} (expected one of {', '.join(PARTS)})")
        found.append(part)
        begin = f"{indent}// BEGIN per-camera {part} (pomona hardened-acl --cameras {' '.join(cameras)})"
        body = [f"{indent}{line}" if line else "" for line in part_lines(part, cameras)]
        return "\n".join([begin, *body, f"{indent}// END per-camera {part}"])

    out = _REGION.sub(fill, text)
    if sorted(found) != sorted(PARTS):
        raise ValueError(f"expected one region each of {', '.join(PARTS)}; found {found or 'none'}")
    return out


def render(src: Path, cameras: list[str]) -> dict[str, str]:
    """Every file this command writes, by name: the two routers and the per-camera session configs."""
    bad = [c for c in cameras if not valid_name(c)]
    if bad or not cameras:
        raise ValueError(f"camera names {bad or cameras}: expected one or more of [A-Za-z0-9_-]{{1,64}}")
    files = {name: render_router((src / name).read_text(), cameras) for name in ROUTERS}
    for cam in dict.fromkeys(cameras):
        for service in PER_CAMERA:
            files[f"{common_name(service, cam)}.json5"] = _SESSION.format(service=service, camera=cam)
    return files


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cameras", nargs="+", default=["cam0"], help="the camera names (default: cam0)")
    p.add_argument(
        "--dir", default=str(HARDENED_DIR), help="the hardened configs to read (default: the shipped)"
    )
    p.add_argument("--out", default="", help="where to write them (default: --dir, in place)")
    p.add_argument("--check", action="store_true", help="write nothing; exit 1 if a file differs")


def run(args: argparse.Namespace) -> int:
    src = Path(args.dir)
    out = Path(args.out or args.dir)
    try:
        files = render(src, args.cameras)
    except (OSError, ValueError) as exc:
        raise SystemExit(f"pomona hardened-acl: {exc}") from None
    differ = [n for n, text in files.items() if not (out / n).is_file() or (out / n).read_text() != text]
    if args.check:
        for name in differ:
            print(f"differs: {out / name}")
        return 1 if differ else 0
    out.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (out / name).write_text(text)
    print(f"wrote {len(files)} files to {out} for cameras {' '.join(args.cameras)} ({len(differ)} changed)")
    return 0
