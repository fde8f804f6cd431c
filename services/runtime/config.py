"""Typed service configuration from TOML files.

Every service config is a dataclass whose fields have defaults (the embedded defaults run the whole
pipeline on one machine). A TOML file overrides any subset; unknown keys and wrong types are errors
that name the file and the field.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path


class ConfigError(ValueError):
    pass


@dataclass
class BusConfig:
    """Zenoh session settings. ``mode`` is client, peer or router; endpoints are zenoh locators."""

    mode: str = "client"
    connect: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    listen: list[str] = field(default_factory=list)
    multicast_scouting: bool = False
    # Session lease: how fast a dead peer's liveliness token disappears (dispatch fails over in ~lease).
    lease_ms: int = 1000
    open_timeout_s: float = 15.0  # keep retrying to reach the router this long at start-up
    # How long a latest-value put (a frame) may wait for room in the send queue before zenoh drops it
    # silently: first fragment, then all fragments of a large message. Zenoh's defaults (1 ms, 50 ms)
    # dropped a fresh session's first 1.3 MB frame in ~6 % of trials on a loaded 2-core box (frame 0 of
    # the camera, never seen by any stage); with these, none in 50 (docs/deploy.md, "Frame accounting").
    # Routers too: a frame to a worker on another box crosses two routers whole (0.5-1.5 MB). With Zenoh's
    # 1 ms at the routers, the first frame across a fresh link was lost once in the suite runs here
    # (tests/integration/test_boxes.py: frame 0, never seen by any stage). The cost: a subscriber that stops
    # reading holds up its router's forwarding of a large message by up to these waits, for at most the
    # session lease (then its link is closed).
    drop_wait_ms: float = 20.0
    drop_wait_fragments_ms: float = 500.0
    config_file: str = ""  # a full zenoh JSON5 config; when set, it wins over the fields above
    # Payloads this big or bigger (frames) go out in a Zenoh shared-memory buffer: a subscriber on the
    # same host maps it instead of receiving a copy over TCP. 0 turns it off; Zenoh falls back to a copy
    # by itself for a remote subscriber or one with shared memory off.
    shm_threshold_bytes: int = 64 * 1024
    shm_pool_bytes: int = 48 * 1024 * 1024  # room for ~30 frames of 640x480 RGB-D in flight


@dataclass
class IdentityConfig:
    robot: str = "harvester1"
    camera: str = "cam0"
    instance: str = ""  # empty: <service>-<pid>


@dataclass
class MetricsConfig:
    port: int = 0  # 0: no /metrics endpoint
    host: str = "127.0.0.1"


@dataclass
class CommonConfig:
    identity: IdentityConfig = field(default_factory=IdentityConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    log_level: str = "INFO"
    # The largest frame this deployment's cameras send (their declared resolution): a compressed link
    # frame larger is refused before it is decoded (image_transport.decompress), bad_image.
    max_frame_width: int = 1920
    max_frame_height: int = 1080


T = typing.TypeVar("T")


def from_dict(cls: type[T], data: dict[str, typing.Any], where: str) -> T:
    """The one dict -> dataclass loader (service configs, estimator options, training configs).

    Missing fields keep their defaults; nested dataclasses, lists and tuples follow the annotations; an
    unknown field or a wrong type raises :class:`ConfigError` naming ``where`` and the field.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(
            f"{where}: unknown field {', '.join(map(repr, unknown))} (known: {', '.join(sorted(names))})"
        )
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(value, hints[name], f"{where}.{name}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:  # a __post_init__ check
        raise ConfigError(f"{where}: {exc}") from None


def _coerce(value: typing.Any, hint: typing.Any, where: str) -> typing.Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return None if value is None else _coerce(value, args[0], where)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return from_dict(hint, value, where)
    if origin is list:
        (item,) = typing.get_args(hint)
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return [_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return tuple(value)
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return dict(value)
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if hint in (int, float, str, bool) and type(value) is not hint:
        raise ConfigError(f"{where}: expected {hint.__name__}, got {value!r}")
    return value


def load_config(cls: type[T], path: str | Path | None = None, overrides: dict | None = None) -> T:
    """Defaults of ``cls``, then the TOML file at ``path``, then ``overrides`` (a nested dict)."""
    data: dict[str, typing.Any] = {}
    where = cls.__name__
    if path:
        p = Path(path)
        where = str(p)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{p}: config file not found") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    if overrides:
        data = _merge(data, overrides)
    return from_dict(cls, data, where)


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def parse_set_options(items: list[str]) -> dict:
    """``["bus.mode=peer", "recognition.threads=2"]`` -> nested dict; values parsed as TOML scalars."""
    out: dict = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE")
        key, raw = item.split("=", 1)
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        node = out
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return out
