"""Whether two runs are the same run: their results bit for bit, and their recordings tick by tick.

`vpm diff A B` takes two run folders (or two `.rrd` files). Runs of one scenario and seed are
the same run whether they ran in one process, as processes on one host, across machines, or
through faults, so any difference is a bug (or a changed setting). What a run measured of the
machine rather than simulated is left out: the agents' planning times (`metrics/planning/*`) and
an emulated run's per-host bytes (`metrics/net/*`).

The recordings are compared with the `rerun` command that comes with rerun-sdk: each is filtered
of those entities and compacted to one chunk per entity (`rerun rrd optimize` with no limits:
where a recording was cut into chunks depends on its run's timing and faults, and `rerun rrd
compare` matches chunks), then compared with `rerun rrd compare --unordered`.
"""

from __future__ import annotations

import json
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from deploy.output.net import rerun_rrd

MEASURED = ("/metrics/planning/", "/metrics/net/")  # entity path prefixes
UNLIMITED = str(1 << 40)
RERUN_TIMEOUT_S = 600.0


class DiffError(RuntimeError):
    """The runs could not be compared (a folder without a run, no rerun command, a bad file)."""


@dataclass
class Difference:
    """What differs between two runs; nothing when they are the same run."""

    results: bool = False  # whether their results were compared (both had a summary)
    result: list[str] = field(default_factory=list)  # how their summaries' results differ
    entities: list[str] = field(default_factory=list)  # recorded entities whose data differ
    detail: str = ""  # what rerun said of the recordings, cut short

    @property
    def same(self) -> bool:
        return not self.result and not self.entities and not self.detail

    def to_json(self) -> dict:
        return {
            "same": self.same,
            "results_compared": self.results,
            "result": self.result,
            "entities": self.entities,
        }

    def __str__(self) -> str:
        if self.same:
            what = "results bit-identical, recordings" if self.results else "recordings"
            return (
                f"the same run: {what} the same tick by tick "
                "(the agents' planning times and the hosts' bytes aside)"
            )
        lines = ["different runs:", *(f"  {line}" for line in self.result)]
        if self.entities:
            lines.append(f"  recorded differently: {', '.join(self.entities)}")
        elif self.detail:
            lines.append(f"  the recordings differ: {self.detail.splitlines()[-1]}")
        return "\n".join(lines)


def _rerun(*args: str | Path) -> subprocess.CompletedProcess:
    try:
        return rerun_rrd(*args, timeout_s=RERUN_TIMEOUT_S)
    except RuntimeError as e:
        raise DiffError(str(e)) from None


def _checked(*args: str | Path) -> str:
    done = _rerun(*args)
    if done.returncode != 0:
        said = (done.stderr or done.stdout).strip().splitlines()
        raise DiffError(f"rerun rrd {args[0]} failed: {said[-1] if said else done.returncode}")
    return done.stdout


def entity_paths(rrd: Path) -> list[str]:
    """Every entity path the recording holds data for (`rerun rrd stats`)."""
    listing = _checked("stats", rrd).splitlines()
    start = next((i for i, line in enumerate(listing) if line.startswith("Num chunks per")), None)
    if start is None:
        raise DiffError(f"rerun rrd stats listed no entities of {rrd}")
    paths = []
    for line in listing[start + 2 :]:
        if not line.startswith("/"):
            break
        paths.append(line.rsplit(": ", 1)[0])
    return paths


def recordings_differ(a: Path, b: Path, work: Path) -> tuple[list[str], str]:
    """(the entities whose data differ, what rerun said) of two recordings, the measured
    entities aside; ([], '') when they hold the same data. `work` holds the files made."""
    canonical = []
    whole = ("--max-size", "64GiB", "--max-rows", UNLIMITED, "--max-rows-if-unsorted", UNLIMITED)
    for name, rrd in (("a", a), ("b", b)):
        drops = [p for p in entity_paths(rrd) if p.startswith(MEASURED)]
        kept, canon = work / f"{name}.kept.rrd", work / f"{name}.canonical.rrd"
        _checked("filter", *[arg for p in drops for arg in ("--drop-entity", p)], rrd, "-o", kept)
        _checked("optimize", *whole, kept, "-o", canon)
        canonical.append(canon)
    compared = _rerun("compare", "--unordered", *canonical)
    if compared.returncode == 0:
        return [], ""
    said = compared.stdout + compared.stderr
    named = [
        line.split("entity_path:", 1)[1] for line in said.splitlines() if "entity_path:" in line
    ]
    entities = sorted({part.split()[0] for part in named if part.split()})
    return entities, "" if entities else said.strip()[-2000:]


def results_differ(a: dict, b: dict) -> list[str]:
    """How two summaries' results differ: the per-tick latency (bit for bit) and the radio's
    counts."""
    out = []
    la, lb = a.get("latency_per_tick"), b.get("latency_per_tick")
    if la is None or lb is None:
        out.append("a summary has no latency_per_tick")
    elif la != lb:
        if len(la) != len(lb):
            n = min(len(la), len(lb))
            out.append(
                f"latency_per_tick: {len(la)} ticks against {len(lb)} (the first {n} equal)"
                if la[:n] == lb[:n]
                else f"latency_per_tick: {len(la)} ticks against {len(lb)}"
            )
        first = next((i for i, (x, y) in enumerate(zip(la, lb, strict=False)) if x != y), None)
        if first is not None:
            worst = max(abs(x - y) for x, y in zip(la, lb, strict=False))
            out.append(
                f"latency_per_tick differs from tick {first + 1} on "
                f"({la[first]!r} against {lb[first]!r}; at most {worst:.3g} apart)"
            )
    ma, mb = a.get("messages") or {}, b.get("messages") or {}
    changed = [k for k in sorted(set(ma) | set(mb)) if ma.get(k) != mb.get(k)]
    if changed:
        out.append(f"radio counts differ: {', '.join(changed)}")
    return out


def _run_files(path: Path) -> tuple[dict | None, Path]:
    """(summary or None, run.rrd) of a run folder, or (None, path) of an .rrd file."""
    if path.is_file():
        return None, path
    rrd, summary = path / "run.rrd", path / "summary.json"
    if not rrd.is_file():
        raise DiffError(f"{path} holds no run.rrd (is it a finished run's folder?)")
    try:
        return json.loads(summary.read_text()), rrd
    except FileNotFoundError:
        return None, rrd
    except ValueError as e:
        raise DiffError(f"{summary} is not a run summary: {e}") from e


def diff_runs(a: Path, b: Path) -> Difference:
    """Compare two runs (folders, or .rrd files: then only the recordings)."""
    summary_a, rrd_a = _run_files(Path(a))
    summary_b, rrd_b = _run_files(Path(b))
    found = Difference()
    if summary_a is not None and summary_b is not None:
        found.results = True
        found.result = results_differ(summary_a, summary_b)
    with tempfile.TemporaryDirectory(prefix="vpm-diff-") as work:
        found.entities, found.detail = recordings_differ(rrd_a, rrd_b, Path(work))
    return found
