"""Typed messages between the world and the agents, and between robots, with a strict msgpack codec.

Everything that crosses a process boundary (or the radio, in-process too) is one of these frozen
dataclasses, encoded by `encode` and decoded by `decode`. Decoding caps the payload size, unpacks
with strict msgpack settings, checks the schema version and every field's type and range, and
raises `BadMessage` on anything else, so a receiver can drop and count it. numpy arrays travel as
{dtype, shape, data} and are rebuilt only for an allowed dtype with a matching byte count.
"""

from __future__ import annotations

import dataclasses
import math
import reprlib
import zlib
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

SCHEMA_VERSION = 1
DEFAULT_MAX_BYTES = 1 << 18
_ARRAY_DTYPES = frozenset({"uint8", "int16", "int32", "int64", "float32", "float64", "bool"})
_ITEMSIZE = {name: np.dtype(name).itemsize for name in _ARRAY_DTYPES}
_MAX_ARRAY_ITEMS = 1 << 20  # also bounds what a compressed array may expand to
_COMPRESS_FROM = 512


class BadMessage(ValueError):
    """A payload that is not a valid message of the expected kind."""


# --- Radio payloads (robot to robot) -------------------------------------------------------------


@dataclass(frozen=True)
class Beacon:
    """Sent by every robot every tick: who and where it is. Hearing one means "in range".

    With gossip on, `known` lists (ugv, row, col, tick): the freshest position the sender knows
    of each UGV, its own entry being where its plan puts it at the next round start."""

    position: tuple[int, int]
    known: tuple[tuple[int, int, int, int], ...] = ()


# Messages that hold arrays set eq=False: the generated == would compare arrays and raise. Compare
# their fields with np.array_equal instead.
@dataclass(frozen=True, eq=False)
class LatencyShare:
    """A UGV's latency belief, for one partner: quantised values and the tick each was observed."""

    values_q: np.ndarray  # uint8 over the free cells: round(value / l_max * 255)
    stamps: (
        np.ndarray
    )  # int32 over the free cells: tick of the observation behind the value, -1 never


@dataclass(frozen=True)
class Detections:
    """The UAV's sightings: UGV index -> (row, col), all made at `seen_tick`."""

    seen_tick: int
    ugvs: tuple[tuple[int, int, int], ...]  # (ugv index, row, col)


RadioBody = Beacon | LatencyShare | Detections


@dataclass(frozen=True)
class Envelope:
    """One radio message: sent by `sender` at `tick`, to everyone in range or only to `to`."""

    sender: str
    tick: int
    body: RadioBody
    to: str | None = None


# --- World <-> agent (lockstep) ------------------------------------------------------------------


@dataclass(frozen=True)
class Observation:
    """What the world tells one agent at the start of tick `tick`: only that agent's own data."""

    agent: str
    tick: int
    position: tuple[int, int]
    inbox: tuple[Envelope, ...] = ()
    detections: tuple[tuple[int, int, int], ...] = ()  # the UAV's own sightings (ugv, row, col)
    # Only for the VPM-T oracle variant (every UGV knows every true position): (ugv, row, col).
    teammates: tuple[tuple[int, int, int], ...] = ()


@dataclass(frozen=True)
class Command:
    """An agent's answer for tick `tick`: its unit moves for this tick and what it radios."""

    agent: str
    tick: int
    moves: tuple[int, ...] = ()
    outbox: tuple[Envelope, ...] = ()


# --- World and agents -> recorder ---------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TickReport:
    """The world's account of one tick, for the recorder: truth a robot never receives."""

    tick: int
    avg_latency: float
    ugv_positions: np.ndarray  # (N, 2) int32
    uav_position: tuple[int, int] | None
    latency_q: np.ndarray  # (rows, cols) uint8: round(latency / l_max * 255)
    links: tuple[tuple[str, str], ...]  # radio deliveries made at this tick (sender, receiver)
    # Counters below are totals since the start of the run.
    sent: int
    delivered: int
    dropped_range: int
    dropped_other: int
    deadline_misses: int = 0
    rejected_bad: int = 0


@dataclass(frozen=True, eq=False)
class Telemetry:
    """An agent's account of its own state after a step: beliefs and plans, for the recorder."""

    agent: str
    tick: int
    plan_s: float = 0.0  # wall time of this step's planning
    path: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2), np.int32))
    particles: np.ndarray = dataclasses.field(
        default_factory=lambda: np.zeros((0, 0, 2), np.int32)
    )  # (robots, particles, 2): the agent's position belief of each robot
    weights: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.float64))
    belief_error: float = -1.0  # filled in by whoever knows the truth; -1 unknown
    rejected_bad: int = 0  # payloads this agent's process dropped as bad, since it started


TELEMETRY_BATCH_MAX = 64  # Telemetry items a TelemetryBatch may carry


@dataclass(frozen=True, eq=False)
class TelemetryBatch:
    """An agent's Telemetry of consecutive steps, oldest first, in one message: a message a step
    cost a tick 12-15% of its time with 11 agent processes on two cores, in the wake-ups of the
    agent's, the router's and the coordinator's threads (docs/distributed.md)."""

    agent: str
    items: tuple[Telemetry, ...]


@dataclass(frozen=True)
class Ack:
    """Coordinator -> world and agents: every tick up to `tick` is recorded for good (in a closed
    segment of the recording), so what was kept to send again for those ticks may go."""

    tick: int


@dataclass(frozen=True)
class GaveUp:
    """Agent host -> world: this host's supervisor has given up on `agents` (one kept failing, or
    its output was refused), stopped them, and will not bring them back; `reason` is its error.
    Without it, a world on another machine would only see their liveliness tokens go, and under
    the `wait` fault policy wait for them, `fault_timeout_s` a tick."""

    host: str  # the host's name (its certificate's under --secure; the machine's name otherwise)
    agents: tuple[str, ...]
    reason: str  # at most GAVE_UP_REASON_MAX characters


GAVE_UP_HOST_MAX = 255
GAVE_UP_REASON_MAX = 4096


# --- World -> hosts (what a host needs to run its agents) ---------------------------------------


@dataclass(frozen=True)
class RunFile:
    """A file a scenario names (its map, the UAV's checkpoint), shipped by value."""

    key: str  # the scenario key that names it: "map.file" or "uav.checkpoint"
    name: str  # its file name, without folders
    sha256: str  # hex digest of `data`
    data: bytes


@dataclass(frozen=True)
class RunSpec:
    """Everything a host needs to build its agents exactly as the world built the run: the run id,
    the validated scenario (as JSON text, parsed again by the host's own strict schema), the files
    it names, and one digest over all of it, so a host can tell a whole spec from a damaged one."""

    run: str
    scenario_json: str
    files: tuple[RunFile, ...]
    digest: str
    # This start of the run (not part of the digest): agents' checkpoints belong to one instance.
    instance: str = ""


# --- Codec ---------------------------------------------------------------------------------------

_KINDS: dict[str, type] = {
    cls.__name__: cls
    for cls in (
        Beacon,
        LatencyShare,
        Detections,
        Envelope,
        Observation,
        Command,
        TickReport,
        Telemetry,
        TelemetryBatch,
        Ack,
        GaveUp,
        RunFile,
        RunSpec,
    )
}


def _pack_array(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a)
    packed = {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.tobytes()}
    if a.nbytes >= _COMPRESS_FROM:
        # Beliefs and latency maps are mostly long runs: zlib at its fastest level shrinks a
        # 50x50 latency share from 10 KB to a few.
        packed["data"] = zlib.compress(packed["data"], 1)
        packed["z"] = True
    return packed


_FIELD_NAMES: dict[type, tuple[str, ...]] = {}  # per message class, its fields in order


def _field_names(cls: type) -> tuple[str, ...]:
    names = _FIELD_NAMES.get(cls)
    if names is None:
        names = _FIELD_NAMES[cls] = tuple(f.name for f in dataclasses.fields(cls))
    return names


def _plain(obj: Any, shared: dict[int, Any] | None) -> Any:
    """What msgpack packs in place of `obj`, which it cannot pack itself: a message as a map of
    its kind and fields, an array as {"__nd__": ...}, a numpy scalar as its Python number.
    msgpack walks everything else (tuples and lists as arrays, and the values this returns) in
    C; walking the whole tree in Python first, as this codec did, was three times slower for a
    40-UGV team's commands, whose beacons carry 40 known positions each."""
    if isinstance(obj, np.ndarray):
        return {"__nd__": _pack_array(obj)}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        if shared is not None and type(obj) is Envelope:
            plain = shared.get(id(obj))
            if plain is None:  # its body's arrays too: they are what is worth converting once
                plain = shared[id(obj)] = _message_deep(obj)
            return plain
        plain = {"__kind__": type(obj).__name__}
        for name in _field_names(type(obj)):
            plain[name] = getattr(obj, name)
        return plain
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):  # (np.float64 is a float, which msgpack packs itself)
        return float(obj)
    raise TypeError(f"can not serialize {type(obj).__name__!r} object")


def _message_deep(obj: Any) -> Any:
    """A message with the messages and arrays in its fields converted too, at any depth (what is
    left, msgpack walks)."""
    if isinstance(obj, np.ndarray):
        return {"__nd__": _pack_array(obj)}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        plain = {"__kind__": type(obj).__name__}
        for name in _field_names(type(obj)):
            plain[name] = _message_deep(getattr(obj, name))
        return plain
    return obj


def _alone(obj: Any) -> Any:
    return _plain(obj, None)


def encode(message: Any, shared: dict[int, Any] | None = None) -> bytes:
    """msgpack bytes of a message (a dataclass of this module).

    `shared` lets a batch of messages that carry the same Envelope objects (the world's
    observations of one tick: a beacon heard by ten robots is in ten inboxes) convert each one
    once: the caller passes the same dict to each encode and keeps the envelopes alive meanwhile
    (it is keyed by object id)."""
    default = _alone if shared is None else (lambda obj: _plain(obj, shared))
    return msgpack.packb({"v": SCHEMA_VERSION, "m": message}, use_bin_type=True, default=default)


# What encode puts before the message itself: {"v": SCHEMA_VERSION, "m": ...}, "m" last.
_ENVELOPE = msgpack.packb({"v": SCHEMA_VERSION, "m": None}, use_bin_type=True)[:-1]


def encode_batch(agent: str, payloads: list[bytes]) -> bytes:
    """encode(TelemetryBatch(agent, items)), from the items' own `encode` payloads, which are
    spliced in rather than encoded again (an agent keeps its telemetry encoded until it is
    recorded)."""
    if not 0 < len(payloads) <= TELEMETRY_BATCH_MAX:
        raise ValueError(f"a TelemetryBatch carries 1 to {TELEMETRY_BATCH_MAX} items")
    packer = msgpack.Packer(use_bin_type=True)
    head = [_ENVELOPE, packer.pack_map_header(3)]
    for part in ("__kind__", "TelemetryBatch", "agent", agent, "items"):
        head.append(packer.pack(part))
    head.append(packer.pack_array_header(len(payloads)))
    cut = len(_ENVELOPE)
    for payload in payloads:
        if not payload.startswith(_ENVELOPE):
            raise ValueError("not a payload of encode")
        head.append(payload[cut:])
    return b"".join(head)


def decode(payload: bytes, expect: type | None = None, max_bytes: int = DEFAULT_MAX_BYTES) -> Any:
    """Decode and validate; raise BadMessage on any fault. `expect` pins the top-level kind."""
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise BadMessage(f"payload is {type(payload).__name__}, not bytes")
    if len(payload) > max_bytes:
        raise BadMessage(f"payload of {len(payload)} bytes exceeds the cap of {max_bytes}")
    try:
        raw = msgpack.unpackb(
            bytes(payload),
            raw=False,
            strict_map_key=True,
            use_list=True,
        )
    except Exception as e:  # msgpack raises several unrelated types for malformed input
        raise BadMessage(f"not msgpack: {type(e).__name__}: {e}") from e
    if not isinstance(raw, dict) or set(raw) != {"v", "m"}:
        raise BadMessage("not a vpm message envelope")
    if type(raw["v"]) is not int or raw["v"] != SCHEMA_VERSION:  # not True, not 1.0
        raise BadMessage(f"schema version {_shown(raw['v'])}, expected {SCHEMA_VERSION}")
    message = _build(raw["m"])
    if expect is not None and not isinstance(message, expect):
        raise BadMessage(f"expected a {expect.__name__}, got a {type(message).__name__}")
    return message


def _build(raw: Any, kinds: tuple[type, ...] | None = None, what: str = "") -> Any:
    """The message `raw` holds, of one of `kinds` (any kind if None); `what` names the field it
    came in, for the error. A message inside another names the kinds it may be before it is
    built, so nesting is as deep as the schema's (an envelope in an observation, a radio payload
    in it) and no deeper."""
    where = f"{what}: " if what else ""
    if not isinstance(raw, dict) or not isinstance(raw.get("__kind__"), str):
        raise BadMessage(f"{where}expected a message object")
    kind = _KINDS.get(raw["__kind__"])
    if kind is None:
        raise BadMessage(f"{where}unknown message kind {_shown(raw['__kind__'])}")
    if kinds is not None and kind not in kinds:
        wanted = " or ".join(k.__name__ for k in kinds)
        raise BadMessage(f"{where}expected {wanted}, got {kind.__name__}")
    names = _field_names(kind)
    unknown = [k for k in raw if k != "__kind__" and k not in names]
    if unknown:  # (keys may be str or bytes: msgpack's strict_map_key allows both)
        raise BadMessage(f"{kind.__name__}: unknown fields {sorted(map(_shown, unknown))}")
    return _VALIDATORS[kind](raw)


# Values shown in error messages: a few levels and characters of them. A full repr of a deeply
# nested list, taken only to be cut to 40 characters, ran out of stack.
_SHORT = reprlib.Repr()
_SHORT.maxlevel, _SHORT.maxstring, _SHORT.maxother = 2, 40, 40


def _shown(v: Any) -> str:
    return _SHORT.repr(v)


def _int(v: Any, what: str, lo: int = -(2**62), hi: int = 2**62) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
        raise BadMessage(f"{what}: expected an integer in [{lo}, {hi}], got {_shown(v)}")
    return v


def _str(v: Any, what: str, optional: bool = False) -> str | None:
    if v is None and optional:
        return None
    if not isinstance(v, str) or not 0 < len(v) <= 64:
        raise BadMessage(f"{what}: expected a short string, got {_shown(v)}")
    return v


def _list(v: Any, what: str, max_len: int = 4096) -> list:
    if not isinstance(v, list) or len(v) > max_len:
        raise BadMessage(f"{what}: expected a list of at most {max_len} items")
    return v


def _cell(v: Any, what: str) -> tuple[int, int]:
    v = _list(v, what, 2)
    if len(v) != 2:
        raise BadMessage(f"{what}: expected [row, col]")
    return _int(v[0], what, 0, 1 << 20), _int(v[1], what, 0, 1 << 20)


def _array(v: Any, what: str, dtype: str) -> np.ndarray:
    # (Checked with `type(...) is` and lengths, not isinstance and sets: what msgpack decodes is
    # plain dicts, lists, ints and bytes, and this runs three times for every telemetry item.)
    if type(v) is not dict or len(v) != 1 or type(a := v.get("__nd__")) is not dict:
        raise BadMessage(f"{what}: expected an array")
    n_keys = len(a)
    if not (
        (n_keys == 3 or (n_keys == 4 and "z" in a))
        and "dtype" in a
        and "shape" in a
        and "data" in a
    ):
        raise BadMessage(f"{what}: expected a {dtype} array")
    if a["dtype"] != dtype or dtype not in _ARRAY_DTYPES or a.get("z", True) is not True:
        raise BadMessage(f"{what}: expected a {dtype} array")
    shape = _list(a["shape"], what, 4)
    for n in shape:
        if type(n) is not int or not 0 <= n <= _MAX_ARRAY_ITEMS:
            _int(n, f"{what}.shape", 0, _MAX_ARRAY_ITEMS)  # raises, saying why
    # Exact (np.prod wrapped around in 64 bits). The dims other than zeros are bounded as well:
    # numpy refuses to make even an empty array whose other dims multiply past its limits.
    count = math.prod(shape)
    data = a["data"]
    # (With no zero dim, the dims' product is the count: only an empty shape is multiplied out.)
    if (
        type(data) is not bytes
        or count > _MAX_ARRAY_ITEMS
        or (count == 0 and math.prod(max(n, 1) for n in shape) > _MAX_ARRAY_ITEMS)
    ):
        raise BadMessage(f"{what}: bad array data")
    expected = count * _ITEMSIZE[dtype]
    if "z" in a:
        data = _inflate(data, expected, what)
    if len(data) != expected:
        raise BadMessage(f"{what}: {len(data)} bytes do not fill shape {shape}")
    if count == 0:  # (an empty plan or weights: the same array, without three numpy calls)
        return np.empty(shape, dtype=dtype)
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def _inflate(data: bytes, expected: int, what: str) -> bytes:
    """zlib-decompress at most `expected` bytes; anything longer or malformed is bad."""
    inflater = zlib.decompressobj()
    try:  # (a max_length of 0 means no limit at all: at least one byte is asked for)
        out = inflater.decompress(data, max(expected, 1))
    except zlib.error as e:
        raise BadMessage(f"{what}: bad compressed data ({e})") from e
    if inflater.unconsumed_tail or not inflater.eof:
        raise BadMessage(f"{what}: compressed data does not match its shape")
    return out


def _triples(v: Any, what: str) -> tuple[tuple[int, int, int], ...]:
    out = []
    for item in _list(v, what, 1024):
        item = _list(item, what, 3)
        if len(item) != 3:
            raise BadMessage(f"{what}: expected [ugv, row, col]")
        out.append((_int(item[0], what, 0, 1 << 16), *_cell(item[1:], what)))
    return tuple(out)


_UGV_MAX, _CELL_MAX, _INT_MAX = 1 << 16, 1 << 20, 2**62


def _known_plain(v: Any) -> tuple[tuple[int, int, int, int], ...] | None:
    """Beacon.known when it is plainly well formed (a list of at most 1024 [ugv, row, col, tick]
    of ints in range), checked in one pass; None for anything else, which _known checks item by
    item to say what is wrong. A 40-UGV team's beacons carry 40 each: the checks one call per
    int were most of decoding an observation."""
    if type(v) is not list or len(v) > 1024:
        return None
    out = []
    for item in v:
        if type(item) is not list or len(item) != 4:
            return None
        who, row, col, tick = item
        if not (
            type(who) is int
            and type(row) is int
            and type(col) is int
            and type(tick) is int
            and 0 <= who <= _UGV_MAX
            and 0 <= row <= _CELL_MAX
            and 0 <= col <= _CELL_MAX
            and 0 <= tick <= _INT_MAX
        ):
            return None
        out.append((who, row, col, tick))
    return tuple(out)


def _known(v: Any) -> tuple[tuple[int, int, int, int], ...]:
    """Beacon.known, item by item (the reference for _known_plain)."""
    known = []
    for item in _list(v, "Beacon.known", 1024):
        item = _list(item, "Beacon.known", 4)
        if len(item) != 4:
            raise BadMessage("Beacon.known: expected [ugv, row, col, tick]")
        who = _int(item[0], "Beacon.known", 0, _UGV_MAX)
        row, col = _cell(item[1:3], "Beacon.known")
        known.append((who, row, col, _int(item[3], "Beacon.known", 0)))
    return tuple(known)


def _beacon(r: dict) -> Beacon:
    raw = r.get("known", [])
    known = _known_plain(raw)
    if known is None:
        known = _known(raw)
    return Beacon(_cell(r.get("position"), "Beacon.position"), known)


def _latency_share(r: dict) -> LatencyShare:
    values = _array(r.get("values_q"), "LatencyShare.values_q", "uint8")
    stamps = _array(r.get("stamps"), "LatencyShare.stamps", "int32")
    if values.ndim != 1 or values.shape != stamps.shape:
        raise BadMessage("LatencyShare: values_q and stamps must be 1-D and the same length")
    return LatencyShare(values, stamps)


def _detections(r: dict) -> Detections:
    return Detections(
        _int(r.get("seen_tick"), "Detections.seen_tick", 0),
        _triples(r.get("ugvs"), "Detections.ugvs"),
    )


def _envelope(r: dict) -> Envelope:
    body = _build(r.get("body"), (Beacon, LatencyShare, Detections), "Envelope.body")
    return Envelope(
        _str(r.get("sender"), "Envelope.sender"),
        _int(r.get("tick"), "Envelope.tick", 0),
        body,
        _str(r.get("to"), "Envelope.to", optional=True),
    )


def _envelopes(v: Any, what: str) -> tuple[Envelope, ...]:
    out = []
    for item in _list(v, what, 256):
        out.append(_build(item, (Envelope,), what))
    return tuple(out)


def _observation(r: dict) -> Observation:
    return Observation(
        _str(r.get("agent"), "Observation.agent"),
        _int(r.get("tick"), "Observation.tick", 0),
        _cell(r.get("position"), "Observation.position"),
        _envelopes(r.get("inbox", []), "Observation.inbox"),
        _triples(r.get("detections", []), "Observation.detections"),
        _triples(r.get("teammates", []), "Observation.teammates"),
    )


def _command(r: dict) -> Command:
    moves = tuple(_int(m, "Command.moves", 0, 4) for m in _list(r.get("moves", []), "moves", 64))
    return Command(
        _str(r.get("agent"), "Command.agent"),
        _int(r.get("tick"), "Command.tick", 0),
        moves,
        _envelopes(r.get("outbox", []), "Command.outbox"),
    )


def _float(v: Any, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise BadMessage(f"{what}: expected a finite number, got {_shown(v)}")
    return float(v)


def _links(v: Any, what: str) -> tuple[tuple[str, str], ...]:
    out = []
    for item in _list(v, what, 1 << 14):
        item = _list(item, what, 2)
        if len(item) != 2:
            raise BadMessage(f"{what}: expected [sender, receiver]")
        out.append((_str(item[0], what), _str(item[1], what)))
    return tuple(out)


def _tick_report(r: dict) -> TickReport:
    uav = r.get("uav_position")
    counts = {
        k: _int(r.get(k, 0), f"TickReport.{k}", 0)
        for k in (
            "sent",
            "delivered",
            "dropped_range",
            "dropped_other",
            "deadline_misses",
            "rejected_bad",
        )
    }
    positions = _array(r.get("ugv_positions"), "TickReport.ugv_positions", "int32")
    latency = _array(r.get("latency_q"), "TickReport.latency_q", "uint8")
    if positions.ndim != 2 or positions.shape[1:] != (2,) or latency.ndim != 2:
        raise BadMessage("TickReport: bad array shapes")
    return TickReport(
        _int(r.get("tick"), "TickReport.tick", 0),
        _float(r.get("avg_latency"), "TickReport.avg_latency"),
        positions,
        None if uav is None else _cell(uav, "TickReport.uav_position"),
        latency,
        _links(r.get("links", []), "TickReport.links"),
        **counts,
    )


def _telemetry(r: dict) -> Telemetry:
    path = _array(r.get("path"), "Telemetry.path", "int32")
    particles = _array(r.get("particles"), "Telemetry.particles", "int32")
    weights = _array(r.get("weights"), "Telemetry.weights", "float64")
    if path.ndim != 2 or particles.ndim != 3 or weights.ndim != 1:
        raise BadMessage("Telemetry: bad array shapes")
    if path.shape[1] != 2 or particles.shape[2] != 2:  # cells are (row, col)
        raise BadMessage("Telemetry: path and particles must be cells (row, col)")
    return Telemetry(
        _str(r.get("agent"), "Telemetry.agent"),
        _int(r.get("tick"), "Telemetry.tick", 0),
        _float(r.get("plan_s", 0.0), "Telemetry.plan_s"),
        path,
        particles,
        weights,
        _float(r.get("belief_error", -1.0), "Telemetry.belief_error"),
        _int(r.get("rejected_bad", 0), "Telemetry.rejected_bad", 0),
    )


def _telemetry_batch(r: dict) -> TelemetryBatch:
    agent = _str(r.get("agent"), "TelemetryBatch.agent")
    raw = _list(r.get("items"), "TelemetryBatch.items", TELEMETRY_BATCH_MAX)
    if not raw:
        raise BadMessage("TelemetryBatch: no items")
    items = tuple(_build(item, (Telemetry,), "TelemetryBatch.items") for item in raw)
    if any(t.agent != agent for t in items):
        raise BadMessage(f"TelemetryBatch: an item is not {_shown(agent)}'s")
    return TelemetryBatch(agent, items)


_MAX_TEXT = 1 << 20  # a scenario as JSON is a few KB
_MAX_FILE = 1 << 26  # a map or a policy checkpoint


def _ack(r: dict) -> Ack:
    return Ack(_int(r.get("tick"), "Ack.tick", 0))


def _gave_up(r: dict) -> GaveUp:
    agents = tuple(_str(a, "GaveUp.agents") for a in _list(r.get("agents"), "GaveUp.agents"))
    return GaveUp(
        _text(r.get("host"), "GaveUp.host", GAVE_UP_HOST_MAX),
        agents,
        _text(r.get("reason"), "GaveUp.reason", GAVE_UP_REASON_MAX),
    )


def _text(v: Any, what: str, max_len: int = _MAX_TEXT) -> str:
    if not isinstance(v, str) or len(v) > max_len:
        raise BadMessage(f"{what}: expected a string of at most {max_len} characters")
    return v


def _hex_digest(v: Any, what: str) -> str:
    v = _text(v, what, 64)
    if len(v) != 64 or any(ch not in "0123456789abcdef" for ch in v):
        raise BadMessage(f"{what}: expected a sha256 hex digest")
    return v


def _run_file(r: dict) -> RunFile:
    data = r.get("data")
    if not isinstance(data, bytes) or len(data) > _MAX_FILE:
        raise BadMessage(f"RunFile.data: expected at most {_MAX_FILE} bytes")
    name = _text(r.get("name"), "RunFile.name", 255)
    if not name or "/" in name or name in (".", ".."):
        raise BadMessage(f"RunFile.name: expected a plain file name, got {_shown(name)}")
    return RunFile(
        _text(r.get("key"), "RunFile.key", 64), name, _hex_digest(r.get("sha256"), "sha256"), data
    )


def _run_spec(r: dict) -> RunSpec:
    files = []
    for item in _list(r.get("files", []), "RunSpec.files", 16):
        files.append(_build(item, (RunFile,), "RunSpec.files"))
    return RunSpec(
        _str(r.get("run"), "RunSpec.run"),
        _text(r.get("scenario_json"), "RunSpec.scenario_json"),
        tuple(files),
        _hex_digest(r.get("digest"), "RunSpec.digest"),
        _text(r.get("instance", ""), "RunSpec.instance", 64),
    )


_VALIDATORS = {
    Beacon: _beacon,
    LatencyShare: _latency_share,
    Detections: _detections,
    Envelope: _envelope,
    Observation: _observation,
    Command: _command,
    TickReport: _tick_report,
    Ack: _ack,
    GaveUp: _gave_up,
    Telemetry: _telemetry,
    TelemetryBatch: _telemetry_batch,
    RunFile: _run_file,
    RunSpec: _run_spec,
}


def message_size(message: Any) -> int:
    """Bytes on the wire."""
    return len(encode(message))
