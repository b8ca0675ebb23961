"""`vpm bench scale`: a large team, in-process and distributed, in one run of the benchmark.

The case is 40 UGVs (and the UAV) on a 250x250 map with 150 obstacles, vision and radio range
10, for 60 ticks: 43 processes when distributed. It prints, as JSON:

- in-process: the time to build the team (map, visibility table, lockstep, agents) and ticks/s
  of the tick loop after it;
- distributed: start-up to tick 0, ticks/s (from the world's own per-tick wall times), and the
  peak memory of the agent processes, RSS and PSS (sampled every second from /proc; the agents
  are forked from the host's zygote, so RSS counts the pages they share with it in each);
- the world's own time per tick (what it computes: every observation, and `Lockstep.advance`),
  measured in-process so that no waiting for agents is in it, with what costs most.

Figures, never asserted (tests run it small, as a smoke test).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import statistics
import tempfile
import time
from pathlib import Path

from deploy.bench import add_run_arguments, met
from deploy.bench.soak import Sampler, memory_figures
from deploy.runtime.child import STATS_FILE
from deploy.runtime.distributed import default_endpoint, run_distributed
from deploy.runtime.local import run_id, run_inprocess
from deploy.scenario.config import Scenario, load_scenario
from deploy.scenario.team import build_team, make_agent, make_lockstep

SCALE_SET = (
    "map.rows=250",
    "map.cols=250",
    "map.obstacles=150",
    "ugv.count=40",
    "ugv.vis_range=10",
    "ugv.comm_range=10",
)
DEFAULT_TICKS = 60
# The goals these figures are held to (docs/distributed.md, Costs).
TARGETS = {
    "inprocess_ticks_s": 10.0,
    "distributed_ticks_s": 5.0,
    "distributed_startup_s": 5.0,
    "agent_rss_mb_peak_max": 150.0,
    # The same bound on PSS: RSS counts every page an agent shares with its zygote (numba, the
    # kernels, the tables) in full in every agent; PSS splits each among the processes sharing
    # it, and is what an agent adds to its host's memory.
    "agent_pss_mb_peak_max": 150.0,
}
FLOORS = ("inprocess_ticks_s", "distributed_ticks_s")  # targets that are lower bounds
WORLD_PROFILE_TICKS = 10
TOP = 6  # the world's costliest functions listed


def _build(sc: Scenario):
    team = build_team(sc)
    lock = make_lockstep(team)
    agents = {n: make_agent(team, n) for n in lock.names}
    return lock, agents


def world_figures(sc: Scenario, ticks: int = WORLD_PROFILE_TICKS) -> dict:
    """The world's own time per tick (observations for every agent, then advance), in-process,
    and the functions it spends most in (ms per tick, own time)."""
    lock, agents = _build(sc)
    lock.advance({n: agents[n].step(lock.observation(n)) for n in lock.names})  # warm: loads
    world_s: list[float] = []  # the kernels from numba's cache, which is not the world's cost
    profile = cProfile.Profile()
    for _ in range(ticks):
        t = time.perf_counter()
        profile.enable()
        observations = {n: lock.observation(n) for n in lock.names}
        profile.disable()
        spent = time.perf_counter() - t
        commands = {n: agents[n].step(observations[n]) for n in lock.names}
        t = time.perf_counter()
        profile.enable()
        lock.advance(commands)
        profile.disable()
        world_s.append(spent + time.perf_counter() - t)
    stats = pstats.Stats(profile)
    rows = sorted(stats.stats.items(), key=lambda item: item[1][2], reverse=True)[:TOP]  # own time
    top = {
        f"{Path(file).name}:{line}({name})": round(own / ticks * 1e3, 3)
        for (file, line, name), (_, _, own, _, _) in rows
    }
    return {
        "world_ms_per_tick": round(statistics.median(world_s) * 1e3, 3),
        "world_costliest_ms_per_tick": top,
    }


def bench_scale(ticks: int = DEFAULT_TICKS, overrides: list[str] | None = None) -> dict:
    """The figures (see the module's docstring); `overrides` are --set KEY=VALUE after the case's."""
    sets = [*SCALE_SET, f"ticks={ticks}", *(overrides or [])]
    sc = load_scenario("paper-ugv", sets)
    world = world_figures(sc, min(WORLD_PROFILE_TICKS, sc.ticks))
    with tempfile.TemporaryDirectory(prefix="vpm-scale-") as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        local = run_inprocess(sc, tmp / "inprocess", progress=False)
        local_wall = time.perf_counter() - t0
        # The run's own build (warm: world_figures built first and loaded the kernels).
        loop_s = max(1e-9, local["wall_s"] - local["startup_s"])
        endpoint = default_endpoint()
        run_dir = tmp / "distributed"
        sampler = Sampler(run_dir, endpoint, run_id(sc, "distributed"), sc.ticks, 1.0, pss=True)
        sampler.start()
        try:
            dist = run_distributed(sc, run_dir, listen=endpoint, progress=False)
        finally:
            sampler.stop.set()
            sampler.join(10)
        tick_s = json.loads((run_dir / STATS_FILE).read_text())["tick_s"]
    memory = memory_figures(sampler.samples, sc.ticks)
    agents = {n: m["rss_mb_peak"] for n, m in memory.items() if n.startswith(("ugv-", "uav"))}
    peaks = [v for v in agents.values() if v is not None]
    pss_peaks: dict[str, float] = {}
    for _, _, pss in sampler.samples.pss:
        for name, mb in pss.items():
            if name.startswith(("ugv-", "uav")):
                pss_peaks[name] = max(mb, pss_peaks.get(name, 0.0))
    figures = {
        "benchmark": "scale",
        "scenario": f"{sc.name}: {sc.map.rows}x{sc.map.cols}, {sc.map.obstacles} obstacles, "
        f"{sc.ugv.count} UGVs ({sc.ugv.planner}), ranges {sc.ugv.vis_range:g}/"
        f"{sc.ugv.comm_range:g}"
        + (f" + UAV ({sc.uav.policy})" if sc.uav.enabled else "")
        + f", {sc.ticks} ticks",
        "set": sets,
        "same_latency": local["latency_per_tick"] == dist["latency_per_tick"],
        "processes": len(dist.get("processes", [])),
        "inprocess_wall_s": round(local_wall, 3),
        "inprocess_build_s": local["startup_s"],
        "inprocess_ticks_s": round(sc.ticks / loop_s, 3),
        "distributed_wall_s": dist.get("wall_s"),
        "distributed_startup_s": dist.get("startup_s"),
        "distributed_ticks_s": round(len(tick_s) / sum(tick_s), 3) if tick_s else None,
        "distributed_tick_ms_median": round(statistics.median(tick_s) * 1e3, 3) if tick_s else None,
        "agent_rss_mb_peak_max": max(peaks) if peaks else None,
        "agent_rss_mb_peak_mean": round(statistics.mean(peaks), 1) if peaks else None,
        # RSS counts pages shared with the zygote in full, in every agent; PSS splits them.
        "agent_pss_mb_peak_max": round(max(pss_peaks.values()), 1) if pss_peaks else None,
        "agent_pss_mb_peak_mean": (
            round(statistics.mean(pss_peaks.values()), 1) if pss_peaks else None
        ),
        "zygote_prepare_s": dist.get("zygote_prepare_s"),
        **world,
        "targets": TARGETS,
    }
    figures["met"] = met(figures, TARGETS, FLOORS)
    return figures


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arguments(parser, DEFAULT_TICKS, "the case's own settings, e.g. ugv.count=20")
