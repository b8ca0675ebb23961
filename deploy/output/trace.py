"""A traced run's timelines (comms.trace) as a breakdown of its ticks and as a trace to look at.

`breakdown` says where a tick goes. The world's parts are timed on its own clock: publishing the
observations, waiting for the commands (and decoding them), advancing, saving its checkpoint,
sending the report. For each agent, the world's round trip (its observation out, its command in)
is split into the agent's own work, timed on the agent's clock (taking the observation to sending
the command: step, checkpoint save, send), and the rest: the wire both ways and the wake-ups at
each end, and the wait for the world to take it (a command that comes while the world is still
publishing waits for it). Neither needs the hosts' clocks to agree, so the split holds across
machines.

`chrome` makes a Chrome trace-event file (open it at https://ui.perfetto.dev or in
chrome://tracing): a track per process, a slice per part of each tick, and an arrow for each
observation and command. Each host's monotonic clock is placed by its wall clock, so the hosts
of a run line up as well as their clocks agree; the processes of one host line up exactly.
"""

from __future__ import annotations

import json
import statistics
from collections import Counter, defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from comms.keys import COORDINATOR, WORLD
from comms.trace import FORMAT, TRACE_DIR

CHROME_FILE = "trace.json"
# The parts of a tick, each from one mark to the next, on one process's clock.
WORLD_PARTS = (
    ("publish", "tick", "published"),
    ("wait", "published", "collected"),
    ("advance", "collected", "advanced"),
    ("checkpoint", "advanced", "saved"),
    ("report", "saved", "reported"),
)
AGENT_PARTS = (
    ("step", "obs", "stepped"),
    ("save", "stepped", "saved"),
    ("send", "saved", "sent"),
    ("send", "stepped", "sent"),  # (without a checkpoint)
)
AGENT_SPANS = (*AGENT_PARTS, ("telemetry", "sent", "telemetry"))  # what Perfetto shows
COORDINATOR_PARTS = (("record", "record", "recorded"),)


def _parts(
    marks: Mapping[str, Mapping[int, int]], tick: int, spans: Sequence[tuple[str, str, str]]
):
    """(part, start ns, end ns) of `tick`, from one process's `marks` (what -> tick -> ns): each
    part once, from the first of its (start, end) pairs whose two marks were made, in order."""
    done = set()
    for part, a, b in spans:
        start, end = marks.get(a, {}).get(tick), marks.get(b, {}).get(tick)
        if part not in done and start is not None and end is not None and end >= start:
            done.add(part)
            yield part, start, end


def _names(spans: Sequence[tuple[str, str, str]]) -> list[str]:
    return list(dict.fromkeys(part for part, _, _ in spans))


class TraceError(ValueError):
    """No trace where one was looked for, or a file that is not one."""


@dataclass(frozen=True)
class ProcessTrace:
    name: str
    pid: int
    host: str
    offset_ns: int  # the host's wall clock minus its monotonic clock
    dropped: int
    marks: list[tuple[int, str, int, str]]  # (monotonic ns, what, tick, agent)


def trace_files(folder: Path) -> list[Path]:
    """The timelines in a run or host folder (in its trace/ subfolder), or in a trace/ folder."""
    inner = folder / TRACE_DIR
    if inner.is_dir():
        return sorted(inner.glob("*.json"))
    return sorted(folder.glob("*.json")) if folder.name == TRACE_DIR else []


def load(folders: Iterable[Path]) -> list[ProcessTrace]:
    """Every process's timeline in `folders` (run, host or trace folders)."""
    traces = []
    for folder in folders:
        files = trace_files(Path(folder))
        if not files:
            raise TraceError(f"no trace in {folder} (run it with --trace)")
        for path in files:
            try:
                data = json.loads(path.read_text())
                if data.get("format") != FORMAT:
                    raise TraceError(f"{path}: not a trace of format {FORMAT}")
                traces.append(
                    ProcessTrace(
                        data["name"],
                        data["pid"],
                        data["host"],
                        data["wall_ns"] - data["monotonic_ns"],
                        data["dropped"],
                        [tuple(m) for m in data["marks"]],
                    )
                )
            except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
                if isinstance(e, TraceError):
                    raise
                raise TraceError(f"{path}: not a trace ({e})") from None
    return traces


def _by_tick(traces: Sequence[ProcessTrace], name: str) -> dict[str, dict[int, int]]:
    """For the processes called `name` (a restarted one has several): what -> tick -> the last
    time it was marked."""
    out: dict[str, dict[int, int]] = defaultdict(dict)
    for t in traces:
        if t.name == name:
            for ns, what, tick, _ in sorted(t.marks):
                out[what][tick] = ns
    return out


def _stats(ns: list[int]) -> dict | None:
    if not ns:
        return None
    ms = sorted(x / 1e6 for x in ns)
    return {
        "median": round(statistics.median(ms), 3),
        "p90": round(ms[min(len(ms) - 1, int(0.9 * len(ms)))], 3),
        "max": round(ms[-1], 3),
    }


def breakdown(traces: Sequence[ProcessTrace]) -> dict:
    """Where the ticks went: the world's parts and, per agent, its round trip split into its own
    work and the rest (milliseconds: median, 90th percentile, max over the ticks)."""
    if not any(t.name == WORLD for t in traces):
        raise TraceError("the trace has no world: give the folder of the run's world too")
    world = _by_tick(traces, WORLD)
    ticks = sorted(world["tick"])
    starts = world["tick"]
    parts = {"tick": _stats([starts[t + 1] - starts[t] for t in ticks if t + 1 in starts])}
    taken: dict[str, list[int]] = defaultdict(list)
    for tick in ticks:
        for part, start, end in _parts(world, tick, WORLD_PARTS):
            taken[part].append(end - start)
    parts.update({part: _stats(taken[part]) for part in _names(WORLD_PARTS)})
    # The world's view of each agent: its observation's last send before its command came.
    sent: dict[str, dict[int, int]] = defaultdict(dict)
    came: dict[str, dict[int, int]] = defaultdict(dict)
    for t in traces:
        if t.name != WORLD:
            continue
        for ns, what, tick, agent in sorted(t.marks):
            if what == "cmd":
                came[agent][tick] = ns
            elif what == "obs" and tick not in came[agent]:
                sent[agent][tick] = ns
    last = Counter(
        max(came, key=lambda a, t=tick: came[a].get(t, -1))
        for tick in ticks
        if any(tick in c for c in came.values())
    )
    hosts = {t.name: t.host for t in traces}
    agents = {}
    for name in sorted(set(sent) | set(came)):
        own = _by_tick(traces, name)
        trips, work, rest = [], [], []
        split: dict[str, list[int]] = defaultdict(list)
        for tick, out in sent[name].items():
            back = came[name].get(tick)
            if back is None:
                continue
            trips.append(back - out)
            if tick in own["obs"] and tick in own["sent"]:
                spent = own["sent"][tick] - own["obs"][tick]
                work.append(spent)
                rest.append(back - out - spent)
                for part, start, end in _parts(own, tick, AGENT_PARTS):
                    split[part].append(end - start)
        agents[name] = {
            "host": hosts.get(name),
            "round_trip": _stats(trips),
            "own_work": _stats(work),
            **{part: _stats(split[part]) for part in _names(AGENT_PARTS)},
            "wire_and_wakeups": _stats(rest),
            "last_to_answer": last.get(name, 0),
        }
    by_host: dict[str, list[str]] = defaultdict(list)
    for t in traces:
        if t.name not in by_host[t.host]:
            by_host[t.host].append(t.name)
    return {
        "ticks": len(ticks),
        "hosts": dict(by_host),
        "world": parts,
        "agents": agents,
        "dropped_marks": sum(t.dropped for t in traces),
    }


def _cell(stats: dict | None) -> str:
    return "-" if stats is None else f"{stats['median']:.3f} / {stats['p90']:.3f}"


def format_breakdown(b: dict) -> str:
    """The breakdown as a few lines of text."""
    hosts = len(b["hosts"])
    lines = [
        f"{b['ticks']} ticks, {sum(map(len, b['hosts'].values()))} processes on {hosts} "
        f"host{'s' if hosts != 1 else ''}; ms, median / 90th percentile"
    ]
    lines.append("world: " + ", ".join(f"{part} {_cell(b['world'][part])}" for part in b["world"]))
    # Across hosts, which host each agent ran on: the wire is theirs.
    host = (lambda a: (a["host"] or "-",)) if hosts > 1 else (lambda a: ())
    rows = [("agent", *(("host",) if hosts > 1 else ()), "round trip", "own work", "step", "save",
             "send", "wire+wake-ups", "last")]  # fmt: skip
    for name, a in b["agents"].items():
        rows.append(
            (
                name,
                *host(a),
                _cell(a["round_trip"]),
                _cell(a["own_work"]),
                _cell(a["step"]),
                _cell(a["save"]),
                _cell(a["send"]),
                _cell(a["wire_and_wakeups"]),
                str(a["last_to_answer"]),
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    missing = [name for name, a in b["agents"].items() if a["own_work"] is None]
    if missing:
        lines.append(
            f"(no timeline of {', '.join(missing)} here: for agents on other hosts, give their "
            "folders too: vpm trace WORLD_DIR HOST_DIR ...)"
        )
    if b["dropped_marks"]:
        lines.append(f"({b['dropped_marks']} marks past the per-process limit were dropped)")
    return "\n".join(lines)


# Arrows: (process kind, mark) -> (message, "s" where it leaves, "f" where it arrives).
_FLOWS = {
    ("world", "obs"): ("obs", "s"),
    ("world", "cmd"): ("cmd", "f"),
    ("agent", "obs"): ("obs", "f"),
    ("agent", "sent"): ("cmd", "s"),
}


def _spans(t: ProcessTrace) -> tuple[tuple[str, str, str], ...]:
    if t.name == WORLD:
        return WORLD_PARTS
    return COORDINATOR_PARTS if t.name == COORDINATOR else AGENT_SPANS


def chrome(traces: Sequence[ProcessTrace]) -> dict:
    """The timelines as Chrome trace events (microseconds from the first mark)."""
    offsets: dict[str, int] = {}
    for t in traces:  # one offset per host: its processes stay exactly in line
        offsets.setdefault(t.host, t.offset_ns)
    base = min((ns + offsets[t.host] for t in traces for ns, *_ in t.marks), default=0)
    order = {WORLD: 0, COORDINATOR: 1}
    flows: dict[tuple[str, int, str], int] = {}
    events: list[dict] = []
    for pid, t in enumerate(sorted(traces, key=lambda t: (order.get(t.name, 2), t.name, t.pid))):
        shift = offsets[t.host] - base
        label = f"{t.name} ({t.host}, pid {t.pid})"
        events.append({"ph": "M", "name": "process_name", "pid": pid, "args": {"name": label}})
        kind = "world" if t.name == WORLD else "agent"
        own: dict[str, dict[int, int]] = defaultdict(dict)
        for ns, what, tick, agent in sorted(t.marks):
            own[what][tick] = ns
            flow = _FLOWS.get((kind, what)) if t.name != COORDINATOR else None
            if flow is not None:
                message, phase = flow
                key = (message, tick, agent if kind == "world" else t.name)
                events.append(
                    {
                        "ph": phase,
                        "id": flows.setdefault(key, len(flows)),
                        "name": message,
                        "cat": "message",
                        "pid": pid,
                        "tid": 0,
                        "ts": (ns + shift) / 1e3,
                        "bp": "e",
                    }
                )
        for tick in sorted({tick for ticks in own.values() for tick in ticks}):
            for part, start, end in _parts(own, tick, _spans(t)):
                events.append(
                    {
                        "ph": "X",
                        "name": part,
                        "pid": pid,
                        "tid": 0,
                        "ts": (start + shift) / 1e3,
                        "dur": (end - start) / 1e3,
                        "args": {"tick": tick},
                    }
                )
    return {"traceEvents": events, "displayTimeUnit": "ms"}


def write_chrome(traces: Sequence[ProcessTrace], path: Path) -> Path:
    path.write_text(json.dumps(chrome(traces), separators=(",", ":")))
    return path
