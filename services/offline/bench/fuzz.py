"""Fuzz the wire codec: every message type's decoder, for M minutes, with Hypothesis.

The msgpack reader (``proto/codec.py``) is hand-written for zero-copy and reads whatever the network sends,
so its contract is tested by the million: for any bytes, ``decode(payload, T)`` for every message type ``T``
and ``decode_header`` either return a message or raise :class:`proto.errors.DecodeError`; anything else
(another exception, a hang) is a crash, a bug to fix. Inputs are drawn by Hypothesis from a corpus seeded
with the golden fixtures (``tests/fixtures/proto_v1``): the fixtures' bytes mutated (flips, cuts, splices,
insertions), their msgpack trees mutated (a value anywhere replaced by another of any type, huge ints,
non-finite floats, deep nesting, array maps that lie about their size), and raw bytes.

  pomona bench fuzz --minutes 2 --json fuzz.json

prints inputs tried, decodes run and crashes (each with its input, hex), and exits 1 on a crash.
"""

from __future__ import annotations

import argparse
import json
import time
import traceback
from pathlib import Path

from services.runtime.paths import REPO_ROOT

FIXTURES = REPO_ROOT / "tests" / "fixtures" / "proto_v1"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--minutes", type=float, default=1.0, help="how long to fuzz (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="Hypothesis seed (default 0)")
    parser.add_argument("--json", type=Path, default=None, help="write the figures (and any crash) here")
    parser.add_argument("--max-crashes", type=int, default=20, help="stop after this many crashes")
    parser.add_argument(
        "--edges",
        action="store_true",
        help="fuzz the edges instead: the ROS 2 camera's messages, link frames, MCAP files, the recorder "
        "(services/offline/bench/fuzz_edges.py)",
    )
    parser.add_argument("--out", type=Path, default=None, help="--edges: write the figures here (as --json)")


def corpus() -> list[bytes]:
    """The golden fixtures' bytes: one well-formed message of every type (and of older shapes)."""
    found = sorted(FIXTURES.glob("*.msgpack"))
    if not found:
        raise FileNotFoundError(f"no golden fixtures in {FIXTURES}")
    return [p.read_bytes() for p in found]


def message_types() -> tuple[type, ...]:
    from proto.v1 import messages as m

    return tuple(m.MESSAGE_TYPES)


def check_one(payload: bytes) -> tuple[int, list[tuple[str, str]]]:
    """Decode ``payload`` with the public entry points (``decode`` as the type its schema names, from
    bytes and from a memoryview; ``decode_header``) and its msgpack tree with every message type's decoder
    (past the schema check, so each type's field decoders see every input). Returns (decodes run,
    crashes): a crash is (where, traceback) for any exception that is not a DecodeError."""
    from proto import codec
    from proto.errors import DecodeError
    from proto.v1 import messages as m

    crashes: list[tuple[str, str]] = []
    n = 0

    def attempt(where: str, fn) -> object:
        nonlocal n
        n += 1
        try:
            return fn()
        except DecodeError:
            return None
        except Exception:  # the contract: DecodeError or a message, nothing else
            crashes.append((where, traceback.format_exc(limit=6)))
            return None

    types = message_types()
    tree = attempt("read", lambda: codec._read(payload))
    schema = (
        tree.get("header", {}).get("schema")
        if isinstance(tree, dict) and isinstance(tree.get("header"), dict)
        else None
    )
    named = [c for c in types if getattr(c, "SCHEMA", None) == schema] or [types[len(payload) % len(types)]]
    for cls in named:
        attempt(f"decode {cls.__name__}", lambda c=cls: codec.decode(payload, c))
        attempt(f"decode {cls.__name__} (memoryview)", lambda c=cls: codec.decode(memoryview(payload), c))
    attempt("decode_header", lambda: codec.decode_header(payload, m.Header))
    if tree is not None:
        for cls in types:
            attempt(f"{cls.__name__} decoder", lambda c=cls: codec._decode_message(tree, c, ""))
    return n, crashes


def strategies(seeds: list[bytes]):
    """A Hypothesis strategy of fuzz inputs built on ``seeds`` (msgpack bytes)."""
    import msgpack
    from hypothesis import strategies as st

    trees = []
    for s in seeds:
        try:
            trees.append(msgpack.unpackb(s, raw=False, strict_map_key=False))
        except Exception:  # a seed that is not msgpack is still a byte seed
            pass

    ints = st.one_of(
        st.integers(-(2**63), 2**64 - 1),
        st.sampled_from([0, -1, 1, 2**31, 2**32, 2**53, 2**63 - 1, 2**63, 2**64 - 1, -(2**63)]),
    )
    floats = st.floats(allow_nan=True, allow_infinity=True)
    scalars = st.one_of(st.none(), st.booleans(), ints, floats, st.text(max_size=80), st.binary(max_size=256))

    def arrays(children):
        lie = st.fixed_dictionaries(
            {
                "dtype": st.sampled_from(["|u1", "<u2", "<f4", "<f8", "<i8", ">f4", "O", "|b1", "<i4"]),
                "shape": st.lists(st.one_of(ints, st.integers(0, 64)), max_size=9),
                "data": st.binary(max_size=512),
            }
        )
        return st.one_of(
            st.lists(children, max_size=6),
            st.dictionaries(st.one_of(st.text(max_size=12), ints), children, max_size=6),
            lie,
        )

    values = st.recursive(scalars, arrays, max_leaves=24)

    def mutate_tree(tree, data):
        """A copy of ``tree`` with one value somewhere replaced (or a key removed, or one added)."""
        import copy

        tree = copy.deepcopy(tree)
        node = tree
        for _ in range(data.draw(st.integers(0, 6))):
            if isinstance(node, dict) and node:
                key = data.draw(st.sampled_from(sorted(node, key=repr)))
                if isinstance(node[key], dict | list) and node[key]:
                    node = node[key]
                    continue
            elif isinstance(node, list) and node:
                i = data.draw(st.integers(0, len(node) - 1))
                if isinstance(node[i], dict | list) and node[i]:
                    node = node[i]
                    continue
            break
        action = data.draw(st.sampled_from(["replace", "delete", "add"]))
        if isinstance(node, dict) and node:
            key = data.draw(st.sampled_from(sorted(node, key=repr)))
            if action == "delete":
                del node[key]
            elif action == "add":
                node[data.draw(st.text(max_size=12))] = data.draw(values)
            else:
                node[key] = data.draw(values)
        elif isinstance(node, list) and node:
            i = data.draw(st.integers(0, len(node) - 1))
            if action == "delete":
                del node[i]
            elif action == "add":
                node.insert(i, data.draw(values))
            else:
                node[i] = data.draw(values)
        else:
            return data.draw(values)
        return tree

    def mutate_bytes(seed: bytes, data) -> bytes:
        b = bytearray(seed)
        for _ in range(data.draw(st.integers(1, 8))):
            op = data.draw(st.sampled_from(["flip", "set", "cut", "insert", "splice", "truncate"]))
            if not b:
                b += data.draw(st.binary(min_size=1, max_size=16))
                continue
            i = data.draw(st.integers(0, len(b) - 1))
            if op == "flip":
                b[i] ^= 1 << data.draw(st.integers(0, 7))
            elif op == "set":
                b[i] = data.draw(
                    st.sampled_from([0x00, 0x7F, 0x80, 0xC1, 0xC4, 0xC6, 0xCF, 0xD3, 0xDD, 0xDF, 0xFF])
                )
            elif op == "cut":
                del b[i : i + data.draw(st.integers(1, 64))]
            elif op == "insert":
                b[i:i] = data.draw(st.binary(min_size=1, max_size=16))
            elif op == "splice":
                other = data.draw(st.sampled_from(seeds))
                j = data.draw(st.integers(0, max(0, len(other) - 1)))
                b[i:] = other[j : j + data.draw(st.integers(1, 4096))]
            else:
                del b[i:]
        return bytes(b)

    @st.composite
    def inputs(draw):
        kind = draw(st.sampled_from(["bytes", "bytes", "tree", "tree", "raw", "value"]))
        if kind == "bytes":
            return mutate_bytes(draw(st.sampled_from(seeds)), _Drawer(draw))
        if kind == "tree" and trees:
            tree = mutate_tree(draw(st.sampled_from(trees)), _Drawer(draw))
            try:
                return msgpack.packb(tree, use_bin_type=True)
            except Exception:  # not packable (an int out of range, say): the seed as is
                return draw(st.sampled_from(seeds))
        if kind == "value":
            try:
                return msgpack.packb(draw(values), use_bin_type=True)
            except Exception:
                return b""
        return draw(st.binary(max_size=2048))

    return inputs()


class _Drawer:
    """``data.draw`` for helpers written against Hypothesis' ``st.data()`` inside a composite."""

    def __init__(self, draw) -> None:
        self.draw = draw


class _TimeUp(BaseException):
    """Ends the Hypothesis run when the time is up (a BaseException: never taken for a failure)."""


def fuzz(minutes: float, seed: int = 0, max_crashes: int = 20) -> dict:
    """Fuzz for ``minutes``; returns the figures: inputs tried, decodes run, crashes (capped)."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import seed as hseed

    seeds = corpus()
    stats = {"inputs": 0, "decodes": 0, "crashes": 0, "slowest_ms": 0.0, "examples": []}
    for s in seeds:  # the corpus itself first: it must decode without a crash too
        n, crashes = check_one(s)
        stats["inputs"] += 1
        stats["decodes"] += n
        stats["crashes"] += len(crashes)
    deadline = time.monotonic() + minutes * 60

    @hseed(seed)
    @settings(
        max_examples=10**9,
        deadline=None,
        database=None,
        derandomize=False,
        suppress_health_check=list(HealthCheck),
        phases=["generate"],  # a crash is recorded, not shrunk: the run goes on for its minutes
    )
    @given(strategies(seeds))
    def one(payload: bytes) -> None:
        if time.monotonic() > deadline or stats["crashes"] >= max_crashes:
            raise _TimeUp
        t = time.perf_counter()
        n, crashes = check_one(payload)
        stats["slowest_ms"] = max(stats["slowest_ms"], round((time.perf_counter() - t) * 1e3, 1))
        stats["inputs"] += 1
        stats["decodes"] += n
        for where, tb in crashes:
            stats["crashes"] += 1
            if len(stats["examples"]) < max_crashes:
                stats["examples"].append(
                    {"decoder": where, "input_hex": payload[:4096].hex(), "traceback": tb}
                )

    t0 = time.monotonic()
    try:
        one()
    except _TimeUp:
        pass
    stats["seconds"] = round(time.monotonic() - t0, 1)
    stats["message_types"] = [c.__name__ for c in message_types()]
    stats["seeds"] = len(seeds)
    return stats


def run(args: argparse.Namespace) -> int:
    if args.edges:
        from services.offline.bench import fuzz_edges

        return fuzz_edges.run(args)
    if args.minutes <= 0:
        print("pomona bench fuzz: --minutes must be > 0")
        return 2
    stats = fuzz(args.minutes, args.seed, args.max_crashes)
    print(
        f"fuzzed {len(stats['message_types'])} message types' decoders and decode_header for "
        f"{stats['seconds']} s: {stats['inputs']} inputs, {stats['decodes']} decodes, "
        f"{stats['crashes']} crashes, slowest input {stats['slowest_ms']} ms (seed {args.seed}, "
        f"{stats['seeds']} golden fixtures as the corpus)"
    )
    for ex in stats["examples"][:3]:
        print(f"crash in {ex['decoder']} on {ex['input_hex'][:120]}...\n{ex['traceback']}")
    if args.json:
        args.json.write_text(json.dumps(stats, indent=2))
    return 1 if stats["crashes"] else 0
