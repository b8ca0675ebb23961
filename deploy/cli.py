"""The `vpm` command line: one small handler per subcommand, all loading scenarios the same way."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from deploy.config import (
    Scenario,
    ScenarioError,
    build_map,
    load_scenario,
    resolve_path,
    start_positions,
)
from world.maps import MapError

DEFAULT_SCENARIO = "paper-ugv"

Handler = Callable[[argparse.Namespace], int]


@dataclass(frozen=True)
class Command:
    """A subcommand: its name, one line of help, how to add its arguments, and its handler."""

    name: str
    help: str
    arguments: Callable[[argparse.ArgumentParser], None]
    handler: Handler


def add_scenario_arguments(parser: argparse.ArgumentParser, optional: bool = False) -> None:
    """SCENARIO (a file or a packaged name) and repeated --set KEY=VALUE."""
    if optional:
        parser.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, metavar="SCENARIO")
    else:
        parser.add_argument("scenario", metavar="SCENARIO", help="a .toml file or a packaged name")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario key, value in TOML (e.g. ugv.tq=20); repeatable",
    )


def _load(args: argparse.Namespace) -> Scenario:
    """The scenario named on the command line, with its --set overrides, validated."""
    return load_scenario(args.scenario, args.set)


# --- check ----------------------------------------------------------------------------------------


def _check_arguments(parser: argparse.ArgumentParser) -> None:
    add_scenario_arguments(parser)


def _check(args: argparse.Namespace) -> int:
    sc = _load(args)
    occupancy = build_map(sc)
    start_positions(sc, occupancy)  # validates given starts against the map
    print(describe(sc, occupancy))
    return 0


def describe(sc: Scenario, occupancy: np.ndarray) -> str:
    """A compact block saying what a scenario sets up."""
    free = int(np.count_nonzero(~occupancy))
    lat, radio = sc.latency, sc.radio
    lines = [
        ("scenario", f"{sc.name}  ({sc.source})"),
        ("map", _map_text(sc, occupancy.shape)),
        ("free", f"{free} cells ({100 * free / occupancy.size:.1f}%)"),
        ("ugvs", _ugv_text(sc)),
        ("planner", _planner_text(sc)),
        ("uav", _uav_text(sc)),
        ("radio", f"{radio.model}  loss {radio.loss:g}  max message {radio.max_message_bytes} B"),
        ("latency", f"l_max {lat.l_max:g}  initial {lat.initial_latency:g}  rate {lat.rate:g}"),
        ("run", f"{sc.ticks} ticks  seed {sc.seed}"),
    ]
    return "\n".join(f"{key:<9} {value}" for key, value in lines)


def _map_text(sc: Scenario, shape: tuple[int, int]) -> str:
    m = sc.map
    if m.file is not None:
        origin = f"file {resolve_path(sc, m.file)}"
    else:
        lo, hi = m.obstacle_side
        origin = f"random, {m.obstacles} obstacles of side {lo}..{hi}"
    return f"{shape[0]} x {shape[1]} cells (rows x cols), {origin}"


def _ugv_text(sc: Scenario) -> str:
    ugv = sc.ugv
    start = ugv.start if isinstance(ugv.start, str) else f"given {[list(p) for p in ugv.start]}"
    return (
        f"{ugv.count}  vis_range {ugv.vis_range:g}  comm_range {ugv.comm_range:g}  "
        f"speed {ugv.speed}  start {start}"
    )


def _planner_text(sc: Scenario) -> str:
    ugv = sc.ugv
    return (
        f"{ugv.planner}  tp {ugv.tp}  tq {ugv.tq}  simulations {ugv.simulations}  "
        f"rrt {ugv.rrt_nodes} nodes, edge {ugv.rrt_edge:g}  particles {ugv.particles}"
    )


def _uav_text(sc: Scenario) -> str:
    uav = sc.uav
    if not uav.enabled:
        return "off"
    text = (
        f"on  policy {uav.policy}  speed {uav.speed}  fov {uav.fov}  comm_range {uav.comm_range:g}  "
        f"particles {uav.particles}  D {uav.weight_gain:g}  heatmap cell {uav.heatmap_cell}  "
        f"start {uav.start if isinstance(uav.start, str) else list(uav.start)}"
    )
    if uav.checkpoint is not None:
        path = resolve_path(sc, uav.checkpoint)
        text += f"  checkpoint {path}{'' if path.is_file() else ' (missing)'}"
    return text


# --- render ---------------------------------------------------------------------------------------


def _render_arguments(parser: argparse.ArgumentParser) -> None:
    add_scenario_arguments(parser)
    parser.add_argument(
        "--out", required=True, metavar="PICTURE.png", help="where to write the PNG"
    )


def _render(args: argparse.Namespace) -> int:
    from deploy.render import render_scenario  # matplotlib only when drawing

    print(render_scenario(_load(args), args.out))
    return 0


# --- bench ----------------------------------------------------------------------------------------


def _bench_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", metavar="NAME", help="which benchmark")
    parser.add_argument("args", nargs=argparse.REMAINDER, help="passed on to the benchmark")


def _bench(args: argparse.Namespace) -> int:
    from deploy import bench

    return bench.main(args.name, args.args) or 0


COMMANDS: tuple[Command, ...] = (
    Command(
        "check", "validate a scenario, build its map and describe it", _check_arguments, _check
    ),
    Command("render", "draw a scenario's start as a PNG", _render_arguments, _render),
    Command("bench", "run a benchmark and print its figures as JSON", _bench_arguments, _bench),
)


def build_parser(commands: Sequence[Command] = COMMANDS) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vpm", description="Visibility-based persistent monitoring by a UGV/UAV team."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in commands:
        p = sub.add_parser(command.name, help=command.help, description=command.help)
        command.arguments(p)
        p.set_defaults(handler=command.handler)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one subcommand; a bad scenario or map prints one line and returns 2."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # argparse's own usage errors and --help
        return e.code if isinstance(e.code, int) else 2
    try:
        return args.handler(args)
    except (ScenarioError, MapError) as e:
        print(f"vpm: error: {' '.join(str(e).splitlines())}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
