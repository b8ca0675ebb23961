"""Checkpoints: an agent's state and the world's, so a restarted process resumes exactly at the
step it last took, before anything of a step goes out (an agent's command; the world's report and
next observations).

Both keep a whole save every FULL_EVERY steps or FULL_S seconds of the process's CPU, whichever
comes first, and in between a write-ahead log of what each step took in (LoggedStore): an agent
(StepStore) logs its observation and the command it answered, the world (WorldStore) the commands
of the tick as they came and its counters. A restart loads the newest whole save and steps it
again through what was logged after it. A step is a deterministic function of the state and what
it took in, so this arrives at exactly the state the process had (an agent whose replayed command
differs from the logged one raises: it is an error, not a guess). On paper-ugv a logged step
costs 0.04 ms where a whole save costs 0.26 ms for a UGV (five times its step) and 0.36 ms for the
world; at 40 UGVs on 250x250 a UGV's whole save is 1.2 ms.

A checkpoint is the agent object pickled, except for read-only knowledge that a fresh build of the
same agent already holds (the map, its visibility table, a trained policy's weights): those are
written as references and re-attached from the fresh agent on load, which keeps a whole save of a
VPM UGV at about 40 KB on paper-ugv. What is read-only: the team's map objects, and the attribute
paths an agent class lists in `checkpoint_static` (e.g. `("pm",)`). A plug-in that lists none is
pickled whole, which is correct and only slower.

Files are written in two alternating generations, each with a SHA-256 of its content, so no write
needs to be atomic: a checkpoint torn by a crash, or damaged later, is detected and the other
generation is used. A checkpoint records the run's instance id: one left by an earlier run into the
same folder is never taken for this run's.

A large array (at least BASE_MIN_BYTES, such as a UGV's latency belief at 250x250, 430 KB) is
not pickled whole in each save: it is written once into a base file, under a name never used before
that holds the content's CRC-32, and each checkpoint holds only the reference and the items that
differ from it (compared bit for bit, so a -0.0 or a NaN comes back exactly). When they come to
more than 1/BASE_DIFF_MAX of the array, a new base is written. A base is written whole under a
temporary name and then renamed, before any checkpoint refers to it, and it is checked against its
name when loaded; bases no generation refers to any more are removed. At 40 UGVs on 250x250 a
UGV's checkpoint went from 1.1 MB (whose SHA-256 was most of a save's 1.1 ms) to about 20-100 KB.

Beside its checkpoint the world keeps a ReportLog: every report the coordinator has not yet
acknowledged, appended as it goes out, so that a restarted world (or a whole run resumed) can send
them again to a coordinator that lost them.
"""

from __future__ import annotations

import hashlib
import importlib
import io
import logging
import os
import pickle
import secrets
import struct
import time
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numba.core.registry import CPUDispatcher as Dispatcher

from comms.messages import BadMessage, Command, Observation, Telemetry, TickReport, decode, encode
from world.server import advance

log = logging.getLogger(__name__)

MAGIC = b"VPMCKPT2"
HEADER = len(MAGIC) + 32  # the magic, then the body's SHA-256
BASE_MIN_BYTES = 1 << 16  # arrays this large are kept as a base file plus the items changed
BASE_DIFF_MAX = 16  # a new base once more than 1/16 of an array's items differ from its base
_BASE = "base"  # the first item of a based array's persistent id


def _resolve(obj: Any, path: str) -> Any:
    for part in path.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            return None
    return obj


def static_objects(agent: Any, team_objects: tuple = ()) -> dict[int, str]:
    """id -> reference of every read-only object of `agent` that a fresh build also holds."""
    refs = {id(o): f"team.{i}" for i, o in enumerate(team_objects) if o is not None}
    for path in getattr(type(agent), "checkpoint_static", ()):
        obj = _resolve(agent, path)
        if obj is not None:
            refs[id(obj)] = f"agent.{path}"
    return refs


def agent_references(team: Any) -> tuple:
    """The team's read-only objects an agent may hold (the map, its table, the starts, and what
    agents in one process share): call it after the agent is built, which may add to the last."""
    return (team.table, team.occupancy, team.ugv_starts, *team.shared.values())


def world_references(team: Any, lock: Any) -> tuple:
    """The read-only objects the world's lockstep holds: the map, its visibility table, and the
    latency field's sight lists (1.2 MB of a paper-ugv world's 1.3)."""
    world = lock.world
    return (team.table, team.occupancy, team.table.occupancy, world.occupancy, world.latency.sight)


def _kernel_name(obj: Any) -> str | None:
    """`module:qualname` of a numba-compiled function an agent holds (a kernel it picked), which
    pickle would otherwise copy by value with its closure, at most of a checkpoint's cost."""
    if type(obj) is Dispatcher:  # exactly: an isinstance check on every object pickled costs
        func = obj.py_func
        if "<locals>" not in func.__qualname__:
            return f"{func.__module__}:{func.__qualname__}"
    return None


def _kernel(name: str) -> Any:
    module, _, qualname = name.partition(":")
    obj: Any = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


def _bits(a: np.ndarray) -> np.ndarray | None:
    """A large C-contiguous numeric array's items as unsigned integers of the same size, flat
    (a view: compared as bits), or None for an array kept in the pickle as it is."""
    if (
        type(a) is not np.ndarray
        or a.nbytes < BASE_MIN_BYTES
        or a.dtype.kind not in "biuf"
        or a.dtype.itemsize not in (1, 2, 4, 8)
        or not a.flags.c_contiguous
    ):
        return None
    return a.reshape(-1).view(f"u{a.dtype.itemsize}")


class _Bases:
    """One store's base files: the newest base of each large array (by the order the pickler
    meets them, which is the same save after save while the agent's structure is), and which
    files each checkpoint generation refers to."""

    def __init__(self, directory: Path, name: str) -> None:
        self.directory = directory
        self.name = name
        self.newest: dict[int, tuple[str, np.ndarray]] = {}  # ordinal -> (file, its items)
        for tmp in directory.glob(f".{name}.*.base.tmp"):  # a write cut off by a crash
            tmp.unlink(missing_ok=True)
        # Until a generation is written by this process, any base on disk may be its.
        on_disk = {p.name for p in directory.glob(f"{name}.*.base")}
        self.referenced: list[set[str]] = [set(on_disk), set(on_disk)]

    def reference(self, ordinal: int, a: np.ndarray, bits: np.ndarray, used: set[str]) -> tuple:
        """The persistent id of array `a` (`bits`: _bits(a)): a base file and the items that
        differ from it, the base written first if it is new."""
        have = self.newest.get(ordinal)
        if have is not None and have[1].shape == bits.shape and have[1].dtype == bits.dtype:
            changed = np.flatnonzero(have[1] != bits)
            if len(changed) * BASE_DIFF_MAX <= len(bits):
                used.add(have[0])
                items = bits[changed].tobytes()
                return (_BASE, ordinal, have[0], a.dtype.str, a.shape, changed.tobytes(), items)
        items = bits.copy()  # the agent changes its arrays in place
        # A name never used before (a restarted process never reuses one), with the CRC-32 of
        # the content, against which the file is checked when loaded.
        file = f"{self.name}.{secrets.token_hex(8)}-{zlib.crc32(items):08x}.base"
        tmp = self.directory / f".{file}.tmp"
        tmp.write_bytes(memoryview(items))
        os.replace(tmp, self.directory / file)  # whole or not at all, before it is referred to
        self.newest[ordinal] = (file, items)
        used.add(file)
        return (_BASE, ordinal, file, a.dtype.str, a.shape, b"", b"")

    def load(self, file: str, dtype: np.dtype) -> np.ndarray:
        """A base file's items (unsigned, flat), checked against the CRC-32 in its name."""
        if not (file.startswith(f"{self.name}.") and file.endswith(".base")) or "/" in file:
            raise pickle.UnpicklingError(f"checkpoint refers to a foreign base {file!r}")
        try:
            data = (self.directory / file).read_bytes()
        except FileNotFoundError:
            raise pickle.UnpicklingError(f"base {file} is missing") from None
        if not file.endswith(f"-{zlib.crc32(data):08x}.base"):
            raise pickle.UnpicklingError(f"base {file} is damaged")
        return np.frombuffer(data, dtype=f"u{dtype.itemsize}")

    def saved(self, generation: int, used: set[str]) -> None:
        """Generation `generation` now refers to `used`: remove the bases no generation needs."""
        stale = self.referenced[generation] - used - self.referenced[generation ^ 1]
        self.referenced[generation] = used
        for file in stale:
            (self.directory / file).unlink(missing_ok=True)
            self.newest = {k: v for k, v in self.newest.items() if v[0] != file}


class _Pickler(pickle.Pickler):
    def __init__(self, file: io.BytesIO, refs: dict[int, str], bases: _Bases | None) -> None:
        super().__init__(file, protocol=5)
        self._refs = refs
        self._bases = bases
        self._based: dict[int, tuple] = {}  # id -> persistent id, of the arrays based this save
        self.used: set[str] = set()  # the base files this save refers to

    def persistent_id(self, obj: Any) -> Any:
        ref = self._refs.get(id(obj))
        if ref is None and type(obj) is np.ndarray and self._bases is not None:
            ref = self._based.get(id(obj))  # met again: the same array, restored as one
            if ref is None and (bits := _bits(obj)) is not None:
                ordinal = len(self._based)
                ref = self._based[id(obj)] = self._bases.reference(ordinal, obj, bits, self.used)
        elif ref is None and (kernel := _kernel_name(obj)) is not None:
            ref = self._refs[id(obj)] = f"kernel.{kernel}"  # a module-level object: id is stable
        return ref


class _Unpickler(pickle.Unpickler):
    def __init__(
        self, file: io.BytesIO, fresh: Any, team_objects: tuple, bases: _Bases | None = None
    ) -> None:
        super().__init__(file)
        self._fresh = fresh
        self._team = team_objects
        self._bases = bases
        self._based: dict[int, np.ndarray] = {}  # ordinal -> the array rebuilt
        self.newest: dict[int, tuple[str, np.ndarray]] = {}  # ordinal -> (base file, its items)

    def _rebuild(self, ref: tuple) -> np.ndarray:
        _, ordinal, file, dtype, shape, changed, items = ref
        if ordinal in self._based:
            return self._based[ordinal]
        if self._bases is None:
            raise pickle.UnpicklingError("checkpoint refers to a base, but none are kept here")
        dtype = np.dtype(dtype)
        base = self._bases.load(file, dtype)
        bits = base.copy()
        bits[np.frombuffer(changed, dtype=np.int64)] = np.frombuffer(items, dtype=bits.dtype)
        self.newest[ordinal] = (file, base)
        out = self._based[ordinal] = bits.view(dtype).reshape(shape)
        return out

    def persistent_load(self, ref: Any) -> Any:
        if isinstance(ref, tuple) and ref and ref[0] == _BASE:
            return self._rebuild(ref)
        kind, _, rest = ref.partition(".")
        if kind == "kernel":
            return _kernel(rest)
        obj = self._team[int(rest)] if kind == "team" else _resolve(self._fresh, rest)
        if obj is None:
            raise pickle.UnpicklingError(f"checkpoint refers to {ref}, which a fresh agent lacks")
        return obj


@dataclass(frozen=True)
class Restored:
    agent: Any
    tick: int  # the last tick the agent stepped
    command: Command | None  # what it answered then (sent again if the world asks again)
    generation: int = 0  # the file it came from
    token: str | None = None  # what the save was given: a LoggedStore's name for its log
    serial: int = 0  # this store's saves counted: of two at the same tick, the later one


class CheckpointStore:
    """One process's whole saves, in two generations: `save` writes the state, `load` (at start)
    reads the newest good one. A LoggedStore decides when to save whole and logs the rest."""

    def __init__(self, directory: Path, name: str, instance: str, team_objects: tuple = ()) -> None:
        self.directory = Path(directory)
        self.name = name
        self.instance = instance
        self.team_objects = team_objects
        self._refs: dict[int, str] | None = None
        self._generation = 0
        self._serial = 0
        self._files: list = [None, None]
        self.directory.mkdir(parents=True, exist_ok=True)
        self._bases = _Bases(self.directory, name)
        self._bases_of: dict[Path, dict] = {}  # each checkpoint read: its arrays' bases

    def _path(self, generation: int) -> Path:
        return self.directory / f"{self.name}.{generation}.ckpt"

    def save(
        self, agent: Any, tick: int, command: Command | None = None, token: str | None = None
    ) -> int:
        """Save `agent` (any state: the world saves its lockstep) as of `tick`, with `token`
        returned by the load; returns the generation written."""
        if self._refs is None:
            self._refs = static_objects(agent, self.team_objects)
        buf = io.BytesIO()
        answer = None if command is None else encode(command)
        pickler = _Pickler(buf, self._refs, self._bases)
        # Two saves may hold the same tick (a restart saves what it loaded again): the serial,
        # counted across restarts, says which is the later.
        self._serial += 1
        pickler.dump((self.instance, tick, self._serial, answer, agent, token))
        body = buf.getvalue()
        data = MAGIC + hashlib.sha256(body).digest() + body
        # Overwritten in place, no rename: a write torn by a crash fails its checksum, and the
        # other generation is used. Keeping both files open saves an open and a rename a tick.
        f = self._files[self._generation]
        if f is None:
            f = self._files[self._generation] = open(self._path(self._generation), "wb")  # noqa: SIM115
        f.seek(0)
        f.write(data)
        f.truncate()
        f.flush()
        self._bases.saved(self._generation, pickler.used)
        self._generation ^= 1
        return self._generation ^ 1

    def _read(self, generation: int, fresh: Any) -> Restored | None:
        path = self._path(generation)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return None
        body = data[HEADER:]
        if data[: len(MAGIC) - 1] == MAGIC[:-1] and data[: len(MAGIC)] != MAGIC:
            log.warning("checkpoint %s is of another version of vpm: not used", path)
            return None
        if (
            data[: len(MAGIC)] != MAGIC
            or hashlib.sha256(body).digest() != data[len(MAGIC) : HEADER]
        ):
            log.warning("checkpoint %s is damaged (truncated or corrupt): not used", path)
            return None
        unpickler = _Unpickler(io.BytesIO(body), fresh, self.team_objects, self._bases)
        try:
            instance, tick, serial, command, agent, token = unpickler.load()
        except Exception as e:  # a checkpoint of another version of the code, a lost base
            log.warning("checkpoint %s cannot be loaded (%s): not used", path, e)
            return None
        if instance != self.instance:
            return None  # an earlier run's
        self._bases_of[path] = unpickler.newest
        answer = None if command is None else decode(command, Command)
        return Restored(agent, tick, answer, generation, token, serial)

    def load(self, fresh: Any) -> Restored | None:
        """The newest usable checkpoint of this run (None: start fresh); `fresh` is a newly built
        agent whose read-only knowledge the checkpoint's references are re-attached from."""
        found = [r for g in (0, 1) if (r := self._read(g, fresh)) is not None]
        if not found:
            return None
        best = max(found, key=lambda r: (r.tick, r.serial))
        generation = best.generation
        self._serial = best.serial
        # The next save overwrites the other generation, never the one just loaded, and diffs
        # its arrays against the bases the loaded one refers to.
        self._bases.newest = self._bases_of[self._path(generation)]
        self._generation = generation ^ 1
        return best


REPORTS_MAX_BYTES = 1 << 24
_RECORD = struct.Struct("<II")  # payload length, CRC-32 of the payload


def _framed(body: bytes) -> bytes:
    """`body` as a record of an append-only log (the report log, a step log): see _records."""
    return _RECORD.pack(len(body), zlib.crc32(body)) + body


def _records(data: bytes) -> Iterator[tuple[int, bytes]]:
    """(end offset, body) of each whole record of a report log, in order, up to a torn one."""
    at = 0
    while at + _RECORD.size <= len(data):
        size, crc = _RECORD.unpack_from(data, at)
        body = data[at + _RECORD.size : at + _RECORD.size + size]
        if len(body) != size or zlib.crc32(body) != crc:
            return
        at += _RECORD.size + size
        yield at, body


class _RollingLog:
    """Append-only files of framed records, each of a tick, a new file every `per_file` ticks;
    a file goes once the ticks in it are all past need (`_forget`). The subclass names and opens
    each new file (`_new_file`) and reads back what it left after a crash."""

    def __init__(self, directory: Path, per_file: int) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.per_file = per_file
        self._files: list[tuple[int, int, Path]] = []  # (first tick, last tick, path), in order
        self._out = None

    def _new_file(self, tick: int) -> tuple[Path, Any]:
        """The path and the open file for records from `tick` on."""
        raise NotImplementedError

    def _adopt(self, path: Path, ticks: list[int]) -> None:
        """Keep `path`, found at start and holding records of `ticks`, or remove it if none."""
        if ticks:
            self._files.append((min(ticks), max(ticks), path))
        else:
            path.unlink()

    def _write(self, tick: int, body: bytes) -> None:
        if self._out is None or tick - self._files[-1][0] >= self.per_file:
            if self._out is not None:
                self._out.close()
            path, self._out = self._new_file(tick)
            self._files.append((tick, tick, path))
        self._out.write(_framed(body))
        self._out.flush()
        first, last, path = self._files[-1]
        self._files[-1] = (first, max(last, tick), path)

    def _forget(self, upto: int) -> None:
        """Remove the files whose every tick is at most `upto`."""
        while self._files and self._files[0][1] <= upto:
            _, _, path = self._files.pop(0)
            if not self._files and self._out is not None:
                self._out.close()
                self._out = None
            path.unlink(missing_ok=True)

    def close(self) -> None:
        if self._out is not None:
            self._out.close()
            self._out = None


class ReportLog(_RollingLog):
    """The world's reports not yet acknowledged by the coordinator (world.server.Journal), on disk.

    Append-only files of length-and-CRC framed reports, a new file every `per_file` ticks; a file
    goes when every report in it is acknowledged. Opened again after a crash, it keeps what reads
    whole up to tick `upto` (the tick the world resumed at) and cuts off the rest: a torn last
    record, or reports of a tick whose checkpoint was lost and that the world will send anew."""

    def __init__(self, directory: Path, upto: int = 0, per_file: int = 250) -> None:
        super().__init__(directory, per_file)
        for path in sorted(self.directory.glob("reports-*.log")):
            self._adopt(path, self._recover(path, upto))

    def _recover(self, path: Path, upto: int) -> list[int]:
        """The ticks of `path`'s whole records up to `upto`; the file is cut after the last."""
        ticks, good, whole = [], 0, 0
        with open(path, "r+b") as f:
            data = f.read()
            for end, body in _records(data):
                whole = end
                try:
                    tick = decode(body, TickReport, REPORTS_MAX_BYTES).tick
                except BadMessage:
                    break
                if tick > upto:
                    break
                ticks.append(tick)
                good = end
            else:
                if whole < len(data):
                    after = f"tick {ticks[-1]}" if ticks else "its start"
                    log.warning("report log %s is torn after %s: cut there", path, after)
            f.truncate(good)
        return ticks

    def _new_file(self, tick: int) -> tuple[Path, Any]:
        path = self.directory / f"reports-{tick:09d}.log"
        return path, open(path, "ab")  # noqa: SIM115

    def append(self, report: TickReport) -> None:
        self._write(report.tick, encode(report))

    def acked(self, tick: int) -> None:
        self._forget(tick)

    def unacked(self) -> list[TickReport]:
        if self._out is not None:
            self._out.flush()
        return [
            decode(body, TickReport, REPORTS_MAX_BYTES)
            for _, _, path in self._files
            for _, body in _records(path.read_bytes())
        ]


_TICK = struct.Struct("<q")  # a telemetry log record's step, before its payload


class TelemetryLog(_RollingLog):
    """An agent's telemetry not yet acknowledged by the coordinator, on disk, as ReportLog keeps
    the world's reports: what comms.transport.AgentLink keeps in memory, written as it is kept.
    So an agent restarted while the coordinator is gone too (the whole run killed, a machine
    with both on it) still sends what its earlier life had sent or kept; its checkpoint holds
    only the steps since its last whole save.

    Files `{name}.telemetry.{life}-{first step}.log`, a life per process start and a new file
    every `per_file` steps; each begins with a record of the run's instance (a file of another
    run is removed), then framed (step, payload) records. A file goes once every step in it is
    acknowledged. `kept`, at start, is what the earlier lives left, one payload a step, in order
    of the steps."""

    def __init__(self, directory: Path, name: str, instance: str, per_file: int = 250) -> None:
        super().__init__(directory, per_file)
        self._prefix = f"{name}.telemetry."
        self._instance = instance.encode()
        by_step: dict[int, bytes] = {}
        life = 0
        for path in sorted(self.directory.glob(f"{self._prefix}*.log")):
            number = path.name[len(self._prefix) :].split("-")[0]
            if not number.isdigit():  # not one of ours
                continue
            life = max(life, int(number))
            self._adopt(path, self._recover(path, by_step))
        self._life = life + 1
        self.kept: list[tuple[int, bytes]] = sorted(by_step.items())

    def _recover(self, path: Path, by_step: dict[int, bytes]) -> list[int]:
        """The steps of `path`'s whole records (into `by_step`); the file is cut after the last,
        and is emptied if it belongs to another run."""
        steps, good = [], 0
        with open(path, "r+b") as f:
            records = _records(f.read())
            header = next(records, None)
            if header is not None and header[1] == self._instance:
                good = header[0]
                for end, body in records:
                    if len(body) < _TICK.size:
                        break
                    (step,) = _TICK.unpack_from(body)
                    by_step[step] = body[_TICK.size :]
                    steps.append(step)
                    good = end
            f.truncate(good)
        return steps

    def _new_file(self, step: int) -> tuple[Path, Any]:
        path = self.directory / f"{self._prefix}{self._life:04d}-{step:09d}.log"
        out = open(path, "wb")  # noqa: SIM115
        out.write(_framed(self._instance))
        return path, out

    def append(self, step: int, payload: bytes) -> None:
        self._write(step, _TICK.pack(step) + payload)

    def acked(self, tick: int) -> None:
        """The coordinator recorded every tick up to `tick`: the telemetry of the steps before it
        (that of step t goes with the report of tick t + 1) is not needed any more."""
        self._forget(tick - 1)


FULL_EVERY = 32  # a process's whole state is saved every this many steps ...
# ... or once the process has spent this much CPU since the last, which bounds what a restart
# replays. CPU, not wall time: at 40 UGVs on 2 cores a round start takes 2 s of wall time but 0.1 s
# of an agent's CPU, and a wall-time bound made a whole save of every agent after every round.
FULL_S = 2.0
_STEP = struct.Struct("<q")  # a logged step's tick, before its record
_OBS_SIZE = struct.Struct("<I")  # in an agent's record: the observation's length, before it


class ReplayError(RuntimeError):
    """Stepping restored state again through its log gave another answer than the one sent."""


class LoggedStore:
    """A process's checkpoints as whole saves and a write-ahead log of steps: `save_step` after
    each step, before anything of it goes out; `load_replaying` at start.

    The whole state goes to a CheckpointStore every `every` steps or `every_s` seconds of CPU
    (time.process_time: every thread of the process); each step in between appends a record (what
    the step took in, as bytes) to the log of the generation last written,
    `{name}.{generation}.steps` (length- and CRC-framed, like the report log).
    A log starts with a header naming the checkpoint it follows (a random token saved in that
    checkpoint), written after the checkpoint: a log that names another (one left by an earlier
    save or an earlier run) holds nothing for it. A record torn by a crash ends the log; nothing
    of its step had gone out. `load` takes the newest whole state and hands it, record by
    record, to `replay`, which steps it again."""

    def __init__(
        self,
        directory: Path,
        name: str,
        instance: str,
        team_objects: tuple = (),
        every: int = FULL_EVERY,
        every_s: float = FULL_S,
    ) -> None:
        self.checkpoints = CheckpointStore(directory, name, instance, team_objects)
        self.every = every
        self.every_s = every_s
        self._log = None
        self._since = every  # steps logged since the last whole save: the first step saves one
        self._full_at = 0.0

    def _log_path(self, generation: int) -> Path:
        return self.checkpoints.directory / f"{self.checkpoints.name}.{generation}.steps"

    def save_step(
        self, state: Any, tick: int, record: bytes, command: Command | None = None
    ) -> None:
        """Save the step of `tick` that left `state` (and answered `command`): its `record`
        appended to the log, or, when one is due, the whole state."""
        if self.full_due():
            self._save_full(state, tick, command)
            return
        self._write(_STEP.pack(tick) + record)
        self._since += 1

    def full_due(self) -> bool:
        """Whether the next `save_step` saves the whole state."""
        return self._since + 1 >= self.every or time.process_time() - self._full_at >= self.every_s

    def _write(self, body: bytes) -> None:
        self._log.write(_framed(body))
        self._log.flush()

    def _save_full(self, state: Any, tick: int, command: Command | None) -> None:
        token = secrets.token_hex(8)
        generation = self.checkpoints.save(state, tick, command, token)
        if self._log is not None:
            self._log.close()
        self._log = open(self._log_path(generation), "wb")  # noqa: SIM115
        self._write(token.encode())
        self._since = 0
        self._full_at = time.process_time()

    def _logged(self, restored: Restored) -> Iterator[tuple[int, bytes]]:
        """(tick, record) of each step logged after `restored`, in order."""
        try:
            data = self._log_path(restored.generation).read_bytes()
        except FileNotFoundError:
            return
        records = _records(data)
        header = next(records, (0, b""))[1]
        if restored.token is None or header != restored.token.encode():
            return  # the log of another save: the checkpoint is the newest state
        for _, body in records:
            (tick,) = _STEP.unpack_from(body)
            yield tick, body[_STEP.size :]

    def load_replaying(
        self, fresh: Any, replay: Callable[[Any, int, bytes], tuple[Any, Command | None]]
    ) -> Restored | None:
        """The state after the last step this process took in this run (None: start fresh);
        `fresh` is newly built (see CheckpointStore.load), and `replay(state, tick, record)`
        steps restored state again, returning it and the command it answered (or None)."""
        restored = self.checkpoints.load(fresh)
        if restored is None:
            return None
        state, tick, command = restored.agent, restored.tick, restored.command
        replayed = 0
        for logged_tick, record in self._logged(restored):
            state, command = replay(state, logged_tick, record)
            tick = logged_tick
            replayed += 1
        if replayed:
            log.info("stepped %d logged ticks again, to tick %d", replayed, tick)
        # A whole save now, into the other generation: the log starts afresh after it, and the
        # generation just loaded (with its log) stays as it is until the save after that.
        self._save_full(state, tick, command)
        return Restored(state, tick, command)


class StepStore(LoggedStore):
    """An agent's checkpoints: each step's observation and command logged, the whole agent
    every FULL_EVERY steps (or FULL_S of CPU). A restart steps the restored agent again through
    the logged observations; an agent's step is a function of its state and observation, so it
    arrives at exactly the state and command it had, and a command that comes out otherwise
    raises. `replayed` is then the telemetry of the whole save restored and of each step stepped
    again after it: what the agent may not have sent before it stopped (its telemetry goes out in
    batches, and a batch waiting goes out before every whole save)."""

    replayed: list[Telemetry]

    def save(self, agent: Any, obs: Observation, command: Command) -> None:
        body = encode(obs)
        record = _OBS_SIZE.pack(len(body)) + body + encode(command)
        self.save_step(agent, obs.tick, record, command)

    def load(self, fresh: Any) -> Restored | None:
        self.replayed = []
        restored = self.load_replaying(fresh, self._replay)
        if restored is not None:
            self.replayed.append(restored.agent.telemetry())
        return restored

    def _replay(self, agent: Any, tick: int, record: bytes) -> tuple[Any, Command]:
        self.replayed.append(agent.telemetry())
        (size,) = _OBS_SIZE.unpack_from(record)
        at = _OBS_SIZE.size
        obs, answer = record[at : at + size], record[at + size :]
        command = agent.step(decode(obs, Observation))
        if encode(command) != answer:
            raise ReplayError(
                f"{self.checkpoints.name} stepped again through tick {tick} answers otherwise "
                "than it did: the agent's step is not a function of its state and observation"
            )
        return agent, command


class WorldStore(LoggedStore):
    """The world's checkpoints: each tick's commands (the bytes as they came) and the server's
    counters logged, the whole lockstep every FULL_EVERY ticks (or FULL_S of CPU); the state saved
    is world.server's (lockstep, stats, report). A restart advances the restored lockstep again
    through the logged commands (world.server.advance), which is deterministic."""

    def save(self, tick: int, state: tuple, commands: list[tuple[str, bytes]]) -> None:
        self.save_step(state, tick, pickle.dumps((commands, state[1]), protocol=5))

    def load(self, fresh: Any) -> Restored | None:
        return self.load_replaying(fresh, self._replay)

    @staticmethod
    def _replay(state: tuple, tick: int, record: bytes) -> tuple[tuple, None]:
        lock = state[0]
        payloads, stats = pickle.loads(record)
        commands = {name: decode(payload, Command) for name, payload in payloads}
        report = advance(lock, commands, stats.rejected)
        if lock.tick != tick:
            raise ReplayError(f"the world stepped again to tick {lock.tick}, not {tick}")
        return (lock, stats, report), None
