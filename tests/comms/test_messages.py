"""The codec round-trips every message and rejects anything else as BadMessage."""

from __future__ import annotations

import contextlib

import msgpack
import numpy as np
import pytest
from codec_examples import examples
from hypothesis import given, settings
from hypothesis import strategies as st

from comms.messages import (
    BadMessage,
    Beacon,
    Command,
    Envelope,
    GaveUp,
    LatencyShare,
    Observation,
    Telemetry,
    TelemetryBatch,
    TickReport,
    decode,
    encode,
    encode_batch,
    message_size,
)


def _equal(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if hasattr(a, "__dataclass_fields__"):
        return type(a) is type(b) and all(
            _equal(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__
        )
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b, strict=True))
    return a == b


@pytest.mark.parametrize("message", examples(), ids=lambda m: type(m).__name__)
def test_round_trip(message):
    assert _equal(decode(encode(message), type(message)), message)


@pytest.mark.parametrize(
    "message",
    [m for m in examples() if isinstance(m, LatencyShare | TickReport | Telemetry)],
    ids=lambda m: type(m).__name__,
)
def test_messages_with_arrays_compare_by_identity(message):
    # eq=False: == never compares arrays (which raises); equal contents are checked field by field.
    again = decode(encode(message), type(message))
    assert message == message and message != again and _equal(message, again)


def _telemetry(agent: str, tick: int) -> Telemetry:
    return Telemetry(
        agent, tick, 0.5, np.ones((tick, 2), np.int32), np.zeros((2, 300, 2), np.int32)
    )


def test_a_batch_spliced_from_payloads_is_the_batch_encoded():
    """An agent keeps its telemetry encoded and sends it in batches made of those bytes."""
    items = [_telemetry("ugv-3", t) for t in (4, 5, 6)]  # the particles are compressed
    payload = encode_batch("ugv-3", [encode(t) for t in items])
    assert payload == encode(TelemetryBatch("ugv-3", tuple(items)))
    back = decode(payload, TelemetryBatch)
    assert back.agent == "ugv-3" and all(map(_equal, back.items, items))
    with pytest.raises(ValueError):
        encode_batch("ugv-3", [])
    with pytest.raises(ValueError):
        encode_batch("ugv-3", [msgpack.packb({"m": 1, "v": 1})])  # not encode's


def _raw(agent: str) -> dict:
    return msgpack.unpackb(encode(_telemetry(agent, 1)))["m"]


@pytest.mark.parametrize(
    "batch, why",
    [
        ({"agent": "ugv-0", "items": []}, "no items"),
        ({"agent": "ugv-0", "items": [{"__kind__": "Ack", "tick": 1}]}, "expected Telemetry"),
        ({"agent": "ugv-0"}, "expected a list"),
        ({"agent": "ugv-0", "items": [_raw("ugv-0"), _raw("ugv-1")]}, "not 'ugv-0'"),
        ({"agent": "ugv-0", "items": [_raw("ugv-0")] * 65}, "at most 64"),
    ],
)
def test_a_bad_batch_is_refused(batch, why):
    payload = msgpack.packb({"v": 1, "m": {"__kind__": "TelemetryBatch", **batch}})
    with pytest.raises(BadMessage, match=why):
        decode(payload, TelemetryBatch)


def test_expected_kind_is_enforced():
    with pytest.raises(BadMessage, match="expected a Command"):
        decode(encode(examples()[0]), Command)


def test_a_host_s_gave_up_round_trips_and_its_fields_are_checked():
    message = GaveUp("h1", ("ugv-0", "uav"), "ugv-0 kept failing (3 restarts)")
    assert decode(encode(message), GaveUp) == message
    for bad in (
        GaveUp("h1", ("",), "why"),  # not an agent's name
        GaveUp("h1", ("x" * 65,), "why"),
        GaveUp("h" * 256, ("ugv-0",), "why"),
        GaveUp("h1", ("ugv-0",), "y" * 4097),
        GaveUp("h1", "ugv-0", "why"),  # a string, not a list of names
    ):
        with pytest.raises(BadMessage, match="GaveUp"):
            decode(encode(bad))


def test_size_cap():
    rng = np.random.default_rng(0)
    share = LatencyShare(
        rng.integers(0, 255, 100_000, dtype=np.uint8), rng.integers(0, 9, 100_000, dtype=np.int32)
    )
    payload = encode(Envelope("a", 0, share))
    assert message_size(Envelope("a", 0, share)) == len(payload) > 100_000
    with pytest.raises(BadMessage, match="exceeds the cap"):
        decode(payload, max_bytes=65_536)


def _array(dtype, shape, data, z=True):
    return {"__nd__": {"dtype": dtype, "shape": shape, "data": data, "z": z}}


def _share(values, stamps):
    return msgpack.packb(
        {"v": 1, "m": {"__kind__": "LatencyShare", "values_q": values, "stamps": stamps}}
    )


def test_compressed_arrays_round_trip_and_bombs_are_refused():
    import zlib

    share = LatencyShare(np.zeros(5000, np.uint8), np.full(5000, -1, np.int32))
    assert message_size(share) < 500
    bomb = _array("uint8", [10], zlib.compress(b"\x00" * 1_000_000))
    good = _array("int32", [10], zlib.compress(b"\x00" * 40))
    with pytest.raises(BadMessage, match="does not match"):
        decode(_share(bomb, good))
    with pytest.raises(BadMessage, match="bad compressed"):
        decode(_share(_array("uint8", [10], b"not zlib"), good))
    with pytest.raises(BadMessage):
        decode(_share(_array("uint8", [10], zlib.compress(b"\x00" * 10), z=1), good))


@pytest.mark.parametrize("particles", [(0, 0, 2), (3, 0, 2), (0, 5, 2)])
def test_an_empty_array_decodes_to_its_shape_and_dtype_writable(particles):
    sent = Telemetry(
        "ugv-1", 4, 0.0, np.zeros((0, 2), np.int32), np.zeros(particles, np.int32), np.zeros(0)
    )
    got = decode(encode(sent), Telemetry)
    for field in ("path", "particles", "weights"):
        want, have = getattr(sent, field), getattr(got, field)
        assert (have.shape, have.dtype) == (want.shape, want.dtype)
        assert have.flags.writeable and have.flags.c_contiguous


def test_an_empty_array_s_compressed_data_is_not_inflated_whole():
    """zlib's max_length of 0 means no limit: a shape of zero items once let 20 KB of payload
    inflate to 20 MB before it was refused."""
    import tracemalloc
    import zlib

    bomb = _array("uint8", [0], zlib.compress(bytes(20 << 20), 9))
    payload = _share(bomb, {"__nd__": {"dtype": "int32", "shape": [0], "data": b""}})
    assert len(payload) < 64 << 10
    tracemalloc.start()
    try:
        with pytest.raises(BadMessage, match="does not match"):
            decode(payload)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20, peak


BAD = [
    b"",
    b"\xc1",
    b"\x93\x01\x02",
    msgpack.packb({"v": 99, "m": {}}),
    msgpack.packb({"v": True, "m": {"__kind__": "Ack", "tick": 1}}),  # True == 1, but not 1
    # Telemetry whose path or particles are not (row, col) cells: the recorder cannot draw them.
    encode(Telemetry("ugv-0", 1, particles=np.zeros((1, 2, 3), np.int32))),
    encode(Telemetry("ugv-0", 1, path=np.zeros((3, 3), np.int32))),
    msgpack.packb({"v": 1.0, "m": {"__kind__": "Ack", "tick": 1}}),
    msgpack.packb({"v": 1, "m": {"__kind__": "Nope"}}),
    msgpack.packb({"v": 1, "m": {"__kind__": "Command", "agent": "a", "tick": -1}}),
    msgpack.packb({"v": 1, "m": {"__kind__": "Command", "agent": "a", "tick": 1, "moves": [7]}}),
    msgpack.packb({"v": 1, "m": {"__kind__": "Command", "agent": 3, "tick": 1}}),
    msgpack.packb({"v": 1, "m": {"__kind__": "Command", "agent": "a", "tick": True}}),
    msgpack.packb({"v": 1, "m": {"__kind__": "Beacon", "position": [1, 2], "x": 1}}),
    msgpack.packb(
        {
            "v": 1,
            "m": {
                "__kind__": "LatencyShare",
                "values_q": {"__nd__": {"dtype": "uint8", "shape": [4], "data": b"\x00\x00"}},
                "stamps": {"__nd__": {"dtype": "int32", "shape": [4], "data": b"\x00" * 16}},
            },
        }
    ),
    msgpack.packb(
        {
            "v": 1,
            "m": {
                "__kind__": "LatencyShare",
                "values_q": {"__nd__": {"dtype": "object", "shape": [1], "data": b"\x00"}},
                "stamps": None,
            },
        }
    ),
    encode(examples()[1])[:-2],
    # A shape whose item count overflows 64 bits (2**64, which wraps to 0) with no data: it
    # escaped as numpy's ValueError from reshape when the count was taken with np.prod.
    _share(
        {"__nd__": {"dtype": "uint8", "shape": [1 << 20, 1 << 20, 1 << 20, 16], "data": b""}},
        {"__nd__": {"dtype": "int32", "shape": [0], "data": b""}},
    ),
]


@pytest.mark.parametrize("payload", BAD)
def test_bad_payloads_are_rejected(payload):
    with pytest.raises(BadMessage):
        decode(payload)


def _observation_with(inbox) -> bytes:
    observation = {"__kind__": "Observation", "agent": "ugv-0", "tick": 1, "position": [0, 0]}
    return msgpack.packb({"v": 1, "m": {**observation, "inbox": inbox}})


@pytest.mark.parametrize(
    ("inbox", "error"),
    [
        ([{"__kind__": "Ack", "tick": 1}], "Observation.inbox: expected Envelope, got Ack"),
        ([7], "Observation.inbox: expected a message object"),
        (
            [{"__kind__": "Envelope", "sender": "ugv-1", "tick": 0, "body": {"__kind__": "Ack"}}],
            "Envelope.body: expected Beacon or LatencyShare or Detections, got Ack",
        ),
    ],
)
def test_a_message_of_the_wrong_kind_inside_another_names_the_field(inbox, error):
    with pytest.raises(BadMessage) as e:
        decode(_observation_with(inbox))
    assert str(e.value) == error


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_escape_as_other_errors(data):
    with contextlib.suppress(BadMessage):
        decode(data)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, len(encode(examples()[0])) - 1), st.integers(0, 255))
def test_corrupted_observation_decodes_or_is_rejected(position, value):
    payload = bytearray(encode(examples()[0]))
    payload[position] = value
    with contextlib.suppress(BadMessage):
        decode(bytes(payload), Observation)


def test_a_batch_sharing_envelopes_encodes_each_once_and_to_the_same_bytes(monkeypatch):
    from comms import messages

    beacon = Envelope("ugv-1", 3, Beacon((1, 2), ((0, 4, 5, 2),)))
    share = Envelope("ugv-2", 3, LatencyShare(np.arange(6, dtype=np.uint8), np.zeros(6, np.int32)))
    obs = [Observation(f"ugv-{i}", 4, (i, i), (beacon, share)) for i in range(3)]
    alone = [encode(o) for o in obs]
    packed = []
    real = messages._pack_array
    monkeypatch.setattr(messages, "_pack_array", lambda a: packed.append(a) or real(a))
    shared: dict = {}
    assert [encode(o, shared) for o in obs] == alone
    assert len(packed) == 2  # the share's two arrays, converted for the first observation only
    assert all(encode(decode(b, Observation)) == b for b in alone)


_KNOWN_ITEM = st.one_of(
    st.integers(-2, 1 << 21),
    st.sampled_from([True, False, 1.0, None, "3", 2**62, 2**62 + 1, (1 << 16) + 1]),
)


@settings(max_examples=400, deadline=None)
@given(
    st.one_of(
        st.lists(st.lists(st.integers(0, 1 << 20), min_size=4, max_size=4), max_size=6),
        st.lists(st.lists(_KNOWN_ITEM, min_size=3, max_size=5), max_size=4),
        st.sampled_from([None, 5, "x", [[1, 2, 3, 4]] * 1025]),
    )
)
def test_beacon_known_one_pass_agrees_with_the_checks_item_by_item(known):
    """The one-pass check of a beacon's `known` either gives what the item-by-item checks give,
    or leaves the payload to them; decoding accepts and refuses exactly what they do."""
    from comms import messages

    try:
        expected = messages._known(known)
    except BadMessage as e:
        expected = e
    fast = messages._known_plain(known)
    if fast is not None:
        assert fast == expected
    payload = msgpack.packb(
        {"v": 1, "m": {"__kind__": "Beacon", "position": [1, 2], "known": known}}
    )
    if isinstance(expected, BadMessage):
        with pytest.raises(BadMessage) as refused:
            decode(payload)
        assert str(refused.value) == str(expected)
    else:
        assert decode(payload).known == expected


def _reference_plain(obj):
    """The conversion `encode` made before it let msgpack walk the tree: everything turned into
    plain values in Python, depth first (its bytes are the reference)."""
    if type(obj) in (int, float, str, bool, bytes, type(None)):
        return obj
    if isinstance(obj, tuple | list):
        return [_reference_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        from comms.messages import _pack_array

        return {"__nd__": _pack_array(obj)}
    if hasattr(obj, "__dataclass_fields__") and not isinstance(obj, type):
        plain = {"__kind__": type(obj).__name__}
        for name in obj.__dataclass_fields__:
            plain[name] = _reference_plain(getattr(obj, name))
        return plain
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    return obj  # msgpack refuses it


def _reference_encode(message) -> bytes:
    return msgpack.packb({"v": 1, "m": _reference_plain(message)}, use_bin_type=True)


_INT_TYPES = (int, np.int64, np.int32, np.uint8, np.int16, np.uint64, np.bool_)
_FLOAT_TYPES = (float, np.float64, np.float32)


@st.composite
def _as_an_agent_might_write_it(draw, value=None):
    """An example message, or `value` inside one, with its ints and floats as numpy scalars of
    any width, its tuples as lists, and now and then what msgpack cannot carry (np.bool_, a set)."""
    if value is None:
        value = draw(st.sampled_from(examples()))
    if isinstance(value, int):
        kind = draw(st.sampled_from(_INT_TYPES))
        return kind(value) if 0 <= value < 256 or kind in (int, np.int64) else value
    if isinstance(value, float):
        return draw(st.sampled_from(_FLOAT_TYPES))(value)
    if isinstance(value, tuple):
        items = [draw(_as_an_agent_might_write_it(v)) for v in value]
        container = draw(st.sampled_from([tuple, list, tuple, list, set]))
        try:
            return container(items)
        except TypeError:  # a set of what cannot be hashed
            return items
    if hasattr(value, "__dataclass_fields__"):
        fields = {
            f: draw(_as_an_agent_might_write_it(getattr(value, f)))
            for f in value.__dataclass_fields__
        }
        return type(value)(**fields)
    return value


@settings(max_examples=300, deadline=None)
@given(_as_an_agent_might_write_it())
def test_encode_gives_the_bytes_of_converting_everything_first(message):
    """msgpack walks the tuples and calls back only for messages, arrays and numpy scalars; the
    bytes are those of converting the whole tree in Python first, and what cannot be encoded
    raises the same exception."""
    try:
        expected = _reference_encode(message)
    except (TypeError, ValueError, OverflowError) as e:
        with pytest.raises(type(e)):
            encode(message)
    else:
        assert encode(message) == expected
        assert encode(message, {}) == expected
