"""Mutated payloads of every message kind decode or raise BadMessage, and nothing else.

A receiver catches only BadMessage, so any other exception a garbled payload raises would crash
its process. Random bytes seldom get past msgpack; these mutations start from valid payloads and
change their trees instead: a field's value (of its own type or another), a key dropped or added,
a list grown past its cap, an array's dtype, shape, data and compression, a valid part of one
message put into another, a message nested in itself. VPM_FUZZ_EXAMPLES sets the example count,
to hunt for longer than the suite's run does.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import math
import os
import sys
import zlib
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest
from codec_examples import examples
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from comms import messages
from comms.messages import (
    Ack,
    BadMessage,
    Beacon,
    GaveUp,
    LatencyShare,
    RunFile,
    RunSpec,
    Telemetry,
    TelemetryBatch,
    TickReport,
    decode,
    encode,
)

MAX_EXAMPLES = int(os.environ.get("VPM_FUZZ_EXAMPLES", "500"))
_MAX_ITEMS = messages._MAX_ARRAY_ITEMS
_MAX_DEPTH = 1000  # msgpack packs and unpacks at most 1024 nested containers
_RECURSION_LIMIT = sys.getrecursionlimit()  # the process's own, before Hypothesis raises it


def _examples() -> list:
    """One valid message of every kind at least, with arrays both plain and compressed and
    envelopes of every body, so each validator is reached: the codec tests' examples, what their
    observation's inbox holds on its own, and the kinds and sizes they leave out."""
    observation, command, report, telemetry = examples()
    wide_share = LatencyShare(np.zeros(600, np.uint8), np.full(600, -1, np.int32))
    data = b"3 3\n...\n.#.\n...\n"
    file = RunFile("map.file", "small.map", hashlib.sha256(data).hexdigest(), data)
    return [
        observation,
        dataclasses.replace(observation, detections=((0, 1, 2),)),
        command,
        report,
        dataclasses.replace(report, latency_q=np.ones((20, 30), np.uint8)),  # compressed
        TickReport(
            7, 0.0, np.zeros((0, 2), np.int32), None, np.zeros((1, 1), np.uint8), (), 0, 0, 0, 0
        ),
        telemetry,
        dataclasses.replace(  # compressed
            telemetry, particles=np.zeros((2, 40, 2), np.int32), weights=np.full(40, 0.025)
        ),
        Telemetry("uav", 0),
        TelemetryBatch("ugv-0", (telemetry, dataclasses.replace(telemetry, tick=6))),
        *observation.inbox,
        *(envelope.body for envelope in observation.inbox),
        Beacon((3, 4), ((0, 3, 4, 7), (1, 9, 9, 6))),
        wide_share,
        Ack(7),
        GaveUp("h1", ("ugv-0", "uav"), "ugv-0 kept failing (3 restarts)"),
        file,
        RunSpec("run-1", '{"seed": 1}', (file,), "0" * 64, "start-1"),
    ]


EXAMPLES = _examples()
# Mutations copy what they change and share the rest, so these trees are never altered.
TREES = [msgpack.unpackb(encode(m), raw=False) for m in EXAMPLES]


def _nodes(tree: Any, path: tuple = ()) -> list[tuple[tuple, Any]]:
    """Every (path, node) of a tree, the root first; a path is the keys and indices to the node."""
    out = [(path, tree)]
    if isinstance(tree, dict):
        for key, value in tree.items():
            out += _nodes(value, (*path, key))
    elif isinstance(tree, list):
        for i, value in enumerate(tree):
            out += _nodes(value, (*path, i))
    return out


def _get(tree: Any, path: tuple) -> Any:
    for step in path:
        tree = tree[step]
    return tree


def _set(tree: Any, path: tuple, value: Any) -> Any:
    """The tree with the node at `path` replaced, copying only the containers on the way."""
    if not path:
        return value
    copy = dict(tree) if isinstance(tree, dict) else list(tree)
    copy[path[0]] = _set(tree[path[0]], path[1:], value)
    return copy


def _depth(tree: Any) -> int:
    if isinstance(tree, dict):
        return 1 + max(map(_depth, tree.values()), default=0)
    if isinstance(tree, list):
        return 1 + max(map(_depth, tree), default=0)
    return 0


# --- Values -------------------------------------------------------------------------------------


def _pick(*strategies: st.SearchStrategy) -> st.SearchStrategy:
    """One of the strategies, each as likely as the others: st.one_of weighs a strategy that is
    itself a one_of by its branches."""
    return st.sampled_from(strategies).flatmap(lambda s: s)


_INTS = st.one_of(
    st.sampled_from(
        [0, 1, 2, 3, 4, -1, 255, 256, 1 << 16, (1 << 16) + 1, _MAX_ITEMS, _MAX_ITEMS + 1]
        + [2**31, 2**62, 2**62 + 1, 2**63 - 1, -(2**63), 2**64 - 1]
    ),
    st.integers(-(2**63), 2**64 - 1),
)
_FLOATS = st.floats() | st.sampled_from([math.nan, math.inf, -math.inf, -0.0, 1e308])
_STRINGS = st.text(max_size=70) | st.sampled_from(
    sorted(messages._KINDS)
    + sorted(messages._ARRAY_DTYPES)
    + ["", "x" * 65, "__kind__", "__nd__", "a/b", "..", "0" * 64]
)
_BYTES = st.binary(max_size=70) | st.builds(zlib.compress, st.binary(max_size=70))
_SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    _INTS,
    _FLOATS,
    _STRINGS,
    _BYTES,
    st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=8)),
    st.builds(msgpack.Timestamp, st.integers(0, 2**34 - 1), st.integers(0, 999_999_999)),
)
_KEYS = _STRINGS | st.binary(max_size=8)
_DTYPES = st.sampled_from(
    sorted(messages._ARRAY_DTYPES) + ["object", "float16", "complex128", "<i4", "U2", "V4", ""]
)
_ANY_DTYPES = _pick(_DTYPES, _SCALARS)
# Dims at the bounds, together: an empty dim beside full ones, counts past the cap and past 64 bits.
_SHAPES = _pick(
    st.lists(st.sampled_from([0, _MAX_ITEMS]), min_size=1, max_size=4),
    st.lists(st.sampled_from([0, 1, 2, 3, _MAX_ITEMS + 1]) | _INTS, max_size=5),
    _SCALARS,
)
_ABSENT = object()


@st.composite
def _arrays(draw, dtypes: st.SearchStrategy = _ANY_DTYPES) -> dict:
    """An {"__nd__": ...} array, its data often exactly the bytes its dtype and shape call for,
    plain or compressed, whole or cut short."""
    dtype = draw(dtypes)
    shape = draw(_SHAPES)
    itemsize = messages._ITEMSIZE.get(dtype, 1) if isinstance(dtype, str) else 1
    exact = isinstance(shape, list) and all(type(d) is int for d in shape)
    nbytes = math.prod(shape) * itemsize if exact else -1
    if not 0 <= nbytes <= 1 << 16:
        nbytes = draw(st.integers(0, 64))
    nbytes = max(0, nbytes + draw(st.sampled_from([0, -1, 1])))
    data = bytes([draw(st.integers(0, 255))]) * nbytes
    if draw(st.booleans()):
        data = zlib.compress(data, 1)
        data = draw(st.sampled_from([data, data[:-1], data + b"\x00", b"not zlib"]))
        z = draw(st.sampled_from([True, _ABSENT, False, 1, 1.0, None, "yes"]))
    else:
        z = draw(st.sampled_from([_ABSENT, True, False]))
    array = {"dtype": dtype, "shape": shape, "data": data}
    if z is not _ABSENT:
        array["z"] = z
    return {"__nd__": array}


_VALUES = st.recursive(
    _pick(_SCALARS, _arrays()),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(_KEYS, inner, max_size=4),
    max_leaves=10,
)


def _is_array(node: Any) -> bool:
    return isinstance(node, dict) and isinstance(node.get("__nd__"), dict)


def _like(node: Any) -> st.SearchStrategy:
    """Values of the type `node` has, to get past the type checks to the range and consistency
    checks behind them."""
    if isinstance(node, bool):
        return st.booleans()
    if isinstance(node, int):
        return _INTS
    if isinstance(node, float):
        return _FLOATS
    if isinstance(node, str):
        return _STRINGS
    if isinstance(node, bytes):
        return _BYTES
    if _is_array(node):
        return _arrays(_pick(st.just(node["__nd__"].get("dtype")), _ANY_DTYPES))
    if isinstance(node, list) and node:
        item = _like(node[0])
        n = len(node)
        return st.lists(item, min_size=n, max_size=n) | st.lists(item, max_size=n + 2)
    return _VALUES


# --- Mutations ----------------------------------------------------------------------------------

SUBTREES = [node for tree in TREES for _, node in _nodes(tree)]
_COPIES = st.integers(1, 3) | st.sampled_from([15, 16, 63, 64, 255, 256, 1023, 1024, 4095, 4096])


def _mutate(data: st.DataObject, tree: Any) -> Any:
    """The tree with one random change at a random place."""
    nodes = _nodes(tree)
    places = {
        "replace": nodes,
        "splice": nodes,
        "delete": nodes[1:],
        "add keys": [(p, n) for p, n in nodes if isinstance(n, dict)],
        "duplicate": [(p, n) for p, n in nodes if isinstance(n, list) and n],
        "array": [(p, n) for p, n in nodes if _is_array(n)],
    }
    op = data.draw(st.sampled_from([op for op, found in places.items() if found]), label="op")
    path, node = data.draw(st.sampled_from(places[op]), label="at")
    if op == "replace":
        return _set(tree, path, data.draw(_pick(_like(node), _VALUES), label="value"))
    if op == "splice":
        return _set(tree, path, data.draw(st.sampled_from(SUBTREES), label="subtree"))
    if op == "array":
        return _set(tree, path, data.draw(_like(node), label="array"))
    if op == "delete":
        parent = _get(tree, path[:-1])
        if isinstance(parent, dict):
            parent = {k: v for k, v in parent.items() if k != path[-1]}
        else:
            parent = parent[: path[-1]] + parent[path[-1] + 1 :]
        return _set(tree, path[:-1], parent)
    if op == "add keys":
        extra = data.draw(st.dictionaries(_KEYS, _VALUES, min_size=1, max_size=3), label="keys")
        return _set(tree, path, {**node, **extra})
    i = data.draw(st.integers(0, len(node) - 1), label="item")
    copies = data.draw(_COPIES, label="copies")
    return _set(tree, path, node[:i] + [node[i]] * copies + node[i:])


def _nest(data: st.DataObject, tree: Any) -> Any:
    """The tree with a message inside another put back in its own place, over and over: an
    envelope whose body is an envelope, an observation in an inbox, up to msgpack's depth."""
    messages_at = [p for p, n in _nodes(tree) if isinstance(n, dict) and "__kind__" in n]
    pairs = [
        (outer, inner)
        for inner in messages_at
        for outer in messages_at
        if len(outer) < len(inner) and inner[: len(outer)] == outer
    ]
    if not pairs:
        return tree
    outer, inner = data.draw(st.sampled_from(pairs), label="nest at")
    step = inner[len(outer) :]
    room = max(1, (_MAX_DEPTH - len(outer) - _depth(_get(tree, inner))) // len(step))
    times = data.draw(_pick(st.just(room), st.integers(1, room)), label="times")
    template, nested = _get(tree, outer), _get(tree, inner)
    for _ in range(times):
        nested = _set(template, step, nested)
    return _set(tree, outer, nested)


def _mutated(data: st.DataObject) -> tuple[bytes, type]:
    """A payload made from a valid one by a few mutations, and the kind it started as."""
    index = data.draw(st.integers(0, len(EXAMPLES) - 1), label="example")
    tree = TREES[index]
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        tree = _mutate(data, tree)
    if data.draw(st.booleans(), label="nest"):
        tree = _nest(data, tree)
    return msgpack.packb(tree, use_bin_type=True), type(EXAMPLES[index])


@contextlib.contextmanager
def _receivers_recursion_limit():
    """Hypothesis raises the recursion limit while a test runs, which would hide a payload nested
    deep enough to run a receiver, under Python's own limit, out of stack."""
    raised = sys.getrecursionlimit()
    sys.setrecursionlimit(_RECURSION_LIMIT)
    try:
        yield
    finally:
        sys.setrecursionlimit(raised)


# --- Tests --------------------------------------------------------------------------------------


def test_the_examples_cover_every_kind_and_decode():
    """A kind added to the codec without an example here would go unfuzzed."""
    assert {type(m).__name__ for m in EXAMPLES} == set(messages._KINDS)
    for m in EXAMPLES:
        assert type(decode(encode(m), type(m))) is type(m)


@settings(
    max_examples=MAX_EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(st.data())
def test_mutated_payloads_decode_or_are_rejected(data):
    """Whatever the mutations make of a valid payload, decoding it, with or without the kind it
    started as expected, returns a message or raises BadMessage."""
    payload, kind = _mutated(data)
    for expect in (None, kind):
        with _receivers_recursion_limit(), contextlib.suppress(BadMessage):
            decode(payload, expect)


# --- What the fuzzing found ---------------------------------------------------------------------


def _nested(wrap: Callable[[Any], Any], times: int, core: Any) -> Any:
    for _ in range(times):
        core = wrap(core)
    return core


def _payload(message: Any) -> bytes:
    return msgpack.packb({"v": 1, "m": message}, use_bin_type=True)


def _empty(dtype: str, shape: list[int]) -> dict:
    return {"__nd__": {"dtype": dtype, "shape": shape, "data": b""}}


# The escapes found with the fuzzing above, each made as small as it goes, so that every run fails
# on them and not only the runs that come across them. The fuzzing makes the last only rarely: it
# takes a float64 array of four dims, one of them empty and the other three at the cap.
FOUND = {
    "unknown keys of str and bytes": _payload({"__kind__": "Ack", "tick": 1, "": 0, b"": 0}),
    "envelopes nested 500 deep": _payload(
        _nested(lambda m: {"__kind__": "Envelope", "body": m}, 500, {})
    ),
    "run specs nested 500 deep": _payload(
        _nested(lambda m: {"__kind__": "RunSpec", "files": [m]}, 500, {})
    ),
    "a value nested 1000 deep, shown in the error": msgpack.packb(
        {"v": _nested(lambda x: [x], 1000, 0), "m": 0}
    ),
    "float64 weights of shape 0 x 2**20 x 2**20 x 2**20": _payload(
        {
            "__kind__": "Telemetry",
            "path": _empty("int32", [0]),
            "particles": _empty("int32", [0]),
            "weights": _empty("float64", [0, _MAX_ITEMS, _MAX_ITEMS, _MAX_ITEMS]),
        }
    ),
}


@pytest.mark.parametrize("payload", FOUND.values(), ids=list(FOUND))
def test_what_the_fuzzing_found_is_rejected(payload):
    """Each of these escaped decoding as an exception other than BadMessage."""
    with pytest.raises(BadMessage):
        decode(payload)
