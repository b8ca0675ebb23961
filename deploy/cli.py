"""The `vpm` command line: one small handler per subcommand, all loading scenarios the same way."""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deploy.scenario.config import Scenario, ScenarioError, load_scenario, resolve_path
from deploy.scenario.plugins import is_plugin, load_factory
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
    from deploy.scenario.ground import build_map, start_positions

    sc = _load(args)
    occupancy = build_map(sc)
    start_positions(sc, occupancy)  # validates given starts against the map
    print(describe(sc, occupancy))
    return 0


def describe(sc: Scenario, occupancy: np.ndarray) -> str:
    """A compact block saying what a scenario sets up."""
    free = int(np.count_nonzero(~occupancy))
    lat = sc.latency
    lines = [
        ("scenario", f"{sc.name}  ({sc.source})"),
        ("map", _map_text(sc, occupancy.shape)),
        ("free", f"{free} cells ({100 * free / occupancy.size:.1f}%)"),
        ("ugvs", _ugv_text(sc)),
        ("planner", _planner_text(sc)),
        ("uav", _uav_text(sc)),
        ("radio", _radio_text(sc)),
        ("latency", f"l_max {lat.l_max:g}  initial {lat.initial_latency:g}  rate {lat.rate:g}"),
        ("run", f"{sc.ticks} ticks  seed {sc.seed}"),
    ]
    return "\n".join(f"{key:<9} {value}" for key, value in lines)


def _map_text(sc: Scenario, shape: tuple[int, int]) -> str:
    m = sc.map
    if m.file is not None:
        origin = f"file {resolve_path(sc, m.file)}"
        if m.crop is not None:
            margin = "one cell" if m.crop_margin_m is None else f"{m.crop_margin_m:g} m"
            origin += f", cropped to its {m.crop} area + {margin}"
    else:
        lo, hi = m.obstacle_side
        origin = f"random, {m.obstacles} obstacles of side {lo}..{hi}"
    size = f"{shape[0]} x {shape[1]} cells (rows x cols)"
    if m.cell_m is not None:  # a metric map: its size in metres too
        size += f" of {m.cell_m:g} m = {shape[0] * m.cell_m:g} x {shape[1] * m.cell_m:g} m"
    return f"{size}, {origin}"


def _length(sc: Scenario, cells: float) -> str:
    """A range in cells, and in metres beside it on a metric map."""
    if sc.map.cell_m is None:
        return f"{cells:g}"
    return f"{cells:g} cells ({cells * sc.map.cell_m:g} m)"


def _radio_text(sc: Scenario) -> str:
    from deploy.scenario.team import radio_params  # the parameters the world will use

    radio = sc.radio
    text = radio.model
    ld = radio_params(sc).log_distance
    if ld is not None:
        reach = f"reach {ld.reach_m(ld.exponent):.4g} m"
        if ld.blocked_exponent is not None:
            n = ld.blocked_exponent
            reach += f", {ld.reach_m(n):.4g} m out of sight (n {n:g})"
        text += (
            f"  tx {ld.tx_power_dbm:g} dBm  L0 {ld.l0_db:g} dB at {ld.d0_m:g} m  "
            f"n {ld.exponent:g}  "
            f"sigma {ld.sigma_db:g} dB  sensitivity {ld.sensitivity_dbm:g} dBm  "
            f"{ld.cell_m:g} m a cell  ({reach} at sigma 0; comm_range unused)"
        )
    return f"{text}  loss {radio.loss:g}  max message {radio.max_message_bytes} B"


def _ugv_text(sc: Scenario) -> str:
    ugv = sc.ugv
    start = ugv.start if isinstance(ugv.start, str) else f"given {[list(p) for p in ugv.start]}"
    return (
        f"{ugv.count}  vis_range {_length(sc, ugv.vis_range)}  "
        f"comm_range {_length(sc, ugv.comm_range)}  speed {ugv.speed}  start {start}"
    )


def _planner_text(sc: Scenario) -> str:
    ugv = sc.ugv
    if is_plugin(ugv.planner):
        factory = load_factory(sc)  # a planner that cannot be imported fails the check here
        where = getattr(inspect.getmodule(factory), "__file__", None) or "?"
        return f"{ugv.planner}  (plug-in, from {where})"
    return (
        f"{ugv.planner}  tp {ugv.tp}  tq {ugv.tq}  simulations {ugv.simulations}  "
        f"rrt {ugv.rrt_nodes} nodes, edge {ugv.rrt_edge:g}  particles {ugv.particles}"
    )


def _uav_text(sc: Scenario) -> str:
    uav = sc.uav
    if not uav.enabled:
        return "off"
    text = (
        f"on  policy {uav.policy}  speed {uav.speed}  fov {_length(sc, uav.fov)}  "
        f"comm_range {_length(sc, uav.comm_range)}  "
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
    from deploy.output.render import render_scenario  # matplotlib only when drawing

    print(render_scenario(_load(args), args.out))
    return 0


# --- run ------------------------------------------------------------------------------------------


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """What every command that carries out a run takes: the scenario, where its output goes,
    its length and seed, its pace, and what to do when a process is absent."""
    add_scenario_arguments(parser, optional=True)
    parser.add_argument("--out", metavar="DIR", help="output folder (default runs/SCENARIO-TIME)")
    parser.add_argument("--ticks", type=int, metavar="N", help="override the scenario's ticks")
    parser.add_argument("--seed", type=int, metavar="S", help="override the scenario's seed")
    parser.add_argument("--rate", type=float, metavar="HZ", help="at most HZ ticks a second")
    parser.add_argument(
        "--deadline",
        type=float,
        default=10.0,
        metavar="S",
        help="seconds to wait for a command (under --on-fault skip)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_fault_argument(parser)


def add_live_arguments(parser: argparse.ArgumentParser, option: str = "--connect") -> None:
    """--view, or `option` URL (a viewer already open): watching the run live."""
    live = parser.add_mutually_exclusive_group()
    live.add_argument(
        "--view",
        action="store_true",
        help="watch the run live: open a Rerun viewer and stream the recording to it (run.rrd "
        "is written as well)",
    )
    live.add_argument(
        option,
        dest="connect",
        metavar="URL",
        help="stream the recording live to a Rerun viewer already open at this gRPC URL, e.g. "
        "rerun+http://127.0.0.1:9876/proxy",
    )


def _run_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arguments(parser)
    parser.add_argument(
        "--inprocess", action="store_true", help="run every agent in this process instead"
    )
    parser.add_argument(
        "--listen",
        metavar="ENDPOINT",
        help="the world server's endpoint (default tcp/127.0.0.1:<a free port>)",
    )
    add_live_arguments(parser)
    parser.add_argument(
        "--resume",
        metavar="DIR",
        type=Path,
        help="go on with the distributed run in DIR, stopped before its end (its supervisor "
        "killed, the machine shut down), with the settings it was started with; the result is the "
        "same as if it had never stopped",
    )
    add_secure_arguments(parser)
    add_trace_argument(parser)


def add_trace_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--trace",
        action="store_true",
        help="time every process's tick loop: writes DIR/trace/ and DIR/trace.json (for "
        "https://ui.perfetto.dev) and prints where the ticks went (see vpm trace)",
    )


def _overrides(args: argparse.Namespace) -> list[str]:
    """--set, with --ticks and --seed as the same overrides."""
    overrides = list(args.set)
    if args.ticks is not None:
        overrides.append(f"ticks={args.ticks}")
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    return overrides


def _run_scenario(args: argparse.Namespace) -> Scenario:
    """The scenario with --set, --ticks and --seed applied."""
    return load_scenario(args.scenario, _overrides(args))


def _out_dir(args: argparse.Namespace, sc: Scenario) -> Path:
    if args.out:
        return Path(args.out)
    return Path("runs") / f"{sc.name}-{time.strftime('%Y%m%d-%H%M%S')}"


def _resume(args: argparse.Namespace) -> int:
    from deploy.runtime.distributed import AlreadyFinished, SupervisorError, resume_distributed

    given = [flag for flag, on in (
        ("SCENARIO", args.scenario != DEFAULT_SCENARIO), ("--set", args.set), ("--ticks", args.ticks),
        ("--seed", args.seed), ("--inprocess", args.inprocess), ("--listen", args.listen),
        ("--rate", args.rate), ("--secure", args.secure), ("--out", args.out),
        ("--view", args.view), ("--connect", args.connect), ("--trace", args.trace),
    ) if on]  # fmt: skip
    if given:
        print(f"vpm: error: --resume goes on with the run's own settings; drop {', '.join(given)}",
              file=sys.stderr)  # fmt: skip
        return 2
    print(f"vpm: resuming the run in {args.resume}", flush=True)
    try:
        summary = resume_distributed(args.resume, progress=not args.no_progress)
    except AlreadyFinished as done:
        print(f"vpm: the run in {args.resume} is finished; nothing to do", flush=True)
        summary = done.summary
    except SupervisorError as e:
        print(f"vpm: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("vpm: interrupted; every process was stopped (resume again)", file=sys.stderr)
        return 130
    _report(summary, args.resume)
    return 0


def _live_url(args: argparse.Namespace) -> str | None:
    """The gRPC URL of the viewer to stream to: --connect's, or a viewer --view opens now.
    Raises SystemExit(2) with one line when no viewer can be opened."""
    if args.connect:
        return args.connect
    if not args.view:
        return None
    from comms.session import free_port
    from deploy.output.net import rerun_binary

    viewer = rerun_binary()
    if viewer is None:
        print("vpm: error: --view: the rerun viewer is not installed", file=sys.stderr)
        raise SystemExit(2)
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        print(
            "vpm: error: --view: no display here; open a viewer elsewhere and pass --connect "
            "URL, or `vpm replay --web` the run afterwards",
            file=sys.stderr,
        )
        raise SystemExit(2)
    port = free_port()
    # Detached: the viewer stays open after the run, for the user to look around.
    subprocess.Popen(
        [viewer, "--port", str(port)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
        env={**os.environ, "RERUN_ANALYTICS": "0"},
    )
    return f"rerun+http://127.0.0.1:{port}/proxy"


def _run(args: argparse.Namespace) -> int:
    if args.resume is not None:
        return _resume(args)
    sc = _run_scenario(args)
    out = _out_dir(args, sc)
    progress = not args.no_progress
    live = _live_url(args)
    if live:
        print(f"vpm: streaming the recording to {live}", flush=True)
    if args.inprocess and args.trace:
        print("vpm: error: --trace times the processes of a distributed run; drop --inprocess",
              file=sys.stderr)  # fmt: skip
        return 2
    if args.inprocess:
        from agents.process import AgentOutputError
        from deploy.runtime.local import run_inprocess

        print(f"vpm: running {sc.name} (seed {sc.seed}, {sc.ticks} ticks) in-process", flush=True)
        try:
            summary = run_inprocess(sc, out, progress=progress, live=live)
        except AgentOutputError as e:
            print(f"vpm: error: {e}", file=sys.stderr)
            return 1
        except (KeyboardInterrupt, SystemError) as e:
            # A Ctrl-C inside a numba kernel comes out as a SystemError around it.
            if not isinstance(e, KeyboardInterrupt) and not isinstance(
                e.__context__, KeyboardInterrupt
            ):
                raise
            rrd = out / "run.rrd"
            kept = f"; {rrd} holds the ticks run so far" if rrd.exists() else ""
            print(f"vpm: interrupted{kept}", file=sys.stderr)
            return 130
    else:
        from deploy.runtime.distributed import default_endpoint

        endpoint = args.listen or default_endpoint()
        refused = _exposure(endpoint, args)
        if refused:
            print(f"vpm: error: {refused}", file=sys.stderr)
            return 2
        print(
            f"vpm: running {sc.name} (seed {sc.seed}, {sc.ticks} ticks) distributed; "
            f"world server listening on {endpoint}",
            flush=True,
        )
        summary, code = _distributed(
            sc, out, endpoint, args, progress, local_agents=None, live=live
        )
        if summary is None:
            return code
    _report(summary, out)
    return 0


def _distributed(sc, out, endpoint, args, progress, local_agents, start_timeout_s=180.0, live=None):
    """run_distributed with the CLI's error handling: (summary, 0), or (None, exit code)."""
    from comms.session import EndpointError
    from deploy.runtime.certs import CertError
    from deploy.runtime.distributed import SupervisorError, run_distributed

    try:
        summary = run_distributed(
            sc,
            out,
            endpoint,
            args.rate,
            progress=progress,
            deadline_s=args.deadline,
            local_agents=local_agents,
            start_timeout_s=start_timeout_s,
            secure=args.secure,
            on_fault=args.on_fault,
            live=live,
            trace=args.trace,
        )
    except (ScenarioError, MapError):
        raise  # one line and exit code 2, from main()
    except CertError as e:
        print(f"vpm: error: --secure: {e}", file=sys.stderr)
        return None, 2
    except EndpointError as e:
        print(f"vpm: error: --listen: {e}", file=sys.stderr)
        return None, 2
    except ValueError as e:  # a bad value no option names (e.g. a ParamError): say what it is
        print(f"vpm: error: {type(e).__name__}: {e}", file=sys.stderr)
        return None, 2
    except SupervisorError as e:
        print(f"vpm: error: {e}", file=sys.stderr)
        return None, 1
    except KeyboardInterrupt:
        print("vpm: interrupted; every process was stopped", file=sys.stderr)
        return None, 130
    return summary, 0


def _report_trace(out: Path, hosts: Sequence[Path] = ()) -> None:
    """A traced run's breakdown and its trace.json, from the run's folder and its `hosts`'
    (nothing for a run without a trace). A world whose agents' timelines are elsewhere says how
    to read them together."""
    from comms.trace import TRACE_DIR

    if not (out / TRACE_DIR).is_dir():
        return
    from deploy.output import trace as tr

    try:
        traces = tr.load([out, *(h for h in hosts if (h / TRACE_DIR).is_dir())])
        figures = tr.breakdown(traces)
    except tr.TraceError as e:
        print(f"vpm: the trace in {out / TRACE_DIR} cannot be read: {e}", file=sys.stderr)
        return
    if any(a["own_work"] is None for a in figures["agents"].values()):
        print(f"vpm: the world's trace is in {out / TRACE_DIR}; read it with the agent hosts' "
              f"folders: vpm trace {out} HOST_DIR ...")  # fmt: skip
        return
    print(tr.format_breakdown(figures))
    print(f"vpm: wrote {tr.write_chrome(traces, out / tr.CHROME_FILE)} (open it in Perfetto)")


def _report(summary: dict, out: Path, hosts: Sequence[Path] = ()) -> None:
    for gone in summary.get("hosts_gave_up", []):  # under --on-fault skip: the run went on
        print(
            f"vpm: host {gone['host']} gave up on {', '.join(gone['agents'])} at tick "
            f"{gone['tick']}; their robots stayed from then on: {gone['reason']}"
        )
    print(
        f"vpm: average latency {summary['avg_latency']:.4f} over {summary['ticks']} ticks "
        f"in {summary['wall_s']:.1f} s; wrote {out / 'run.rrd'} and {out / 'summary.json'}"
    )
    _report_trace(out, hosts)


def add_fault_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--on-fault",
        choices=("wait", "skip"),
        default="wait",
        help="when a process is absent (crashed, restarting, cut off): 'wait' pauses the "
        "simulated clock until it is back, so the result is unchanged (default); 'skip' counts "
        "its command as missed and its robot stays",
    )


def add_secure_arguments(parser: argparse.ArgumentParser, listens: bool = True) -> None:
    parser.add_argument(
        "--secure",
        type=Path,
        metavar="DIR",
        help="mutual TLS and access control on every link, with the certificates in DIR "
        "(vpm certs DIR)",
    )
    if listens:
        parser.add_argument(
            "--insecure",
            action="store_true",
            help="listen beyond loopback without --secure anyway (anyone who can reach the "
            "endpoint can then read the run and command its robots)",
        )


def _exposure(endpoint: str, args: argparse.Namespace) -> str | None:
    """Why this listen endpoint is refused, or None."""
    from comms.session import endpoint_address, is_loopback

    try:
        endpoint_address(endpoint)
    except ValueError as e:
        return f"--listen: {e}"
    if args.secure is None and not args.insecure and not is_loopback(endpoint):
        return (
            f"--listen {endpoint}: beyond loopback without --secure, anyone who can reach it "
            "could read the run and command its robots; add --secure DIR (vpm certs DIR), or "
            "--insecure on a network you trust"
        )
    return None


# --- world, host: one run across machines ----------------------------------------------------------


def _world_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arguments(parser)
    parser.add_argument(
        "--listen",
        required=True,
        metavar="ENDPOINT",
        help="where the world's router listens, e.g. tcp/192.168.1.10:7447 (hosts connect here)",
    )
    parser.add_argument(
        "--agents",
        default="",
        metavar="NAMES",
        help="agents to run on this machine too (comma-separated, or 'all'; default none)",
    )
    parser.add_argument(
        "--start-timeout",
        type=float,
        default=600.0,
        metavar="S",
        help="seconds to wait for every agent to join (default 600)",
    )
    add_live_arguments(parser, "--viewer")
    add_secure_arguments(parser)
    add_trace_argument(parser)


def _world(args: argparse.Namespace) -> int:
    from deploy.runtime.child import agent_names
    from deploy.runtime.host import HostError, choose_agents, parse_agents

    sc = _run_scenario(args)
    out = _out_dir(args, sc)
    try:
        wanted = parse_agents(args.agents) if args.agents else []
        local = choose_agents(wanted, agent_names(sc))
    except HostError as e:
        print(f"vpm: error: {e}", file=sys.stderr)
        return 2
    refused = _exposure(args.listen, args)
    if refused:
        print(f"vpm: error: {refused}", file=sys.stderr)
        return 2
    print(
        f"vpm: world of {sc.name} (seed {sc.seed}, {sc.ticks} ticks) listening on {args.listen}"
        + (f"; running {', '.join(local)} here" if local else ""),
        flush=True,
    )
    live = _live_url(args)
    if live:
        print(f"vpm: streaming the recording to {live}", flush=True)
    summary, code = _distributed(
        sc, out, args.listen, args, not args.no_progress, local, args.start_timeout, live
    )
    if summary is None:
        return code
    _report(summary, out)
    return 0


def _host_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--connect",
        required=True,
        metavar="ENDPOINT",
        help="the world's endpoint (vpm world --listen)",
    )
    parser.add_argument(
        "--agents",
        required=True,
        metavar="NAMES",
        help="the agents to run on this machine: comma-separated (ugv-0,ugv-3) or 'all'",
    )
    parser.add_argument(
        "--out", metavar="DIR", help="this host's folder (default runs/RUN-host-TIME)"
    )
    parser.add_argument(
        "--wait",
        type=float,
        default=600.0,
        metavar="S",
        help="seconds to wait for the world to answer (default 600)",
    )
    parser.add_argument("--no-progress", action="store_true", help="quieter start-up")
    add_secure_arguments(parser, listens=False)
    parser.add_argument(
        "--name", metavar="NAME", help="this host router's certificate name (with --secure)"
    )
    parser.add_argument(
        "--trace",
        action="store_true",
        help="time this host's agents' tick loops into DIR/trace/ (merge with the world's: vpm "
        "trace WORLD_DIR DIR ...)",
    )


def _host(args: argparse.Namespace) -> int:
    from comms.session import EndpointError
    from deploy.runtime.certs import CertError
    from deploy.runtime.host import HostError, HostParams, SupervisorError, parse_agents, run_host

    try:
        record = run_host(
            args.connect,
            parse_agents(args.agents),
            Path(args.out) if args.out else None,
            HostParams(
                wait_s=args.wait,
                progress=not args.no_progress,
                secure=args.secure,
                name=args.name,
                trace=args.trace,
            ),
        )
    except CertError as e:
        print(f"vpm: error: --secure: {e}", file=sys.stderr)
        return 2
    except EndpointError as e:
        print(f"vpm: error: --connect: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # a bad value no option names: say what it is
        print(f"vpm: error: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    except HostError as e:
        print(f"vpm: error: {e}", file=sys.stderr)
        return 2 if str(e).startswith(("--agents", "--name")) else 1
    except SupervisorError as e:
        print(f"vpm: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("vpm: interrupted; every process of this host was stopped", file=sys.stderr)
        return 130
    print(f"vpm: host done: {', '.join(record['agents'])} ran to the end of run {record['run']}")
    if args.trace:
        print(f"vpm: this host's trace is in {record['out']}/trace: merge it with the world's, "
              f"vpm trace WORLD_DIR {record['out']}")  # fmt: skip
    return 0


# --- trace: where a traced run's ticks went -------------------------------------------------------


def _trace_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "folders",
        nargs="+",
        type=Path,
        metavar="DIR",
        help="the run's folder (vpm run/world --trace) and, for a run across machines, each "
        "host's (vpm host --trace), copied here",
    )
    parser.add_argument("--json", action="store_true", help="print the breakdown as JSON")
    parser.add_argument(
        "--out", type=Path, metavar="FILE", help="the Perfetto trace (default DIR/trace.json)"
    )


def _trace(args: argparse.Namespace) -> int:
    from deploy.output import trace as tr

    try:
        traces = tr.load(args.folders)
        figures = tr.breakdown(traces)
    except tr.TraceError as e:
        print(f"vpm: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(figures, indent=1) if args.json else tr.format_breakdown(figures))
    path = tr.write_chrome(traces, args.out or args.folders[0] / tr.CHROME_FILE)
    print(f"vpm: wrote {path} (open it in Perfetto)", file=sys.stderr if args.json else sys.stdout)
    return 0


# --- certs: a secure run's credentials ------------------------------------------------------------


def _certs_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("directory", metavar="DIR", help="where to write them (must not exist)")
    parser.add_argument(
        "scenario",
        nargs="?",
        default=DEFAULT_SCENARIO,
        metavar="SCENARIO",
        help="whose agents get certificates (default paper-ugv)",
    )
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument(
        "--hosts", type=int, default=4, metavar="N", help="host routers h1..hN (default 4)"
    )
    parser.add_argument(
        "--names", default="", metavar="A,B", help="more process names to certify (observers)"
    )
    parser.add_argument("--days", type=int, default=365, metavar="D", help="validity (365)")


def _certs(args: argparse.Namespace) -> int:
    from deploy.runtime.certs import CertError, default_names, make_certs
    from deploy.runtime.child import agent_names

    sc = _load(args)
    names = default_names(agent_names(sc), args.hosts)
    extra = [n.strip() for n in args.names.split(",") if n.strip()]
    names["readers"] += [n for n in extra if n not in names["readers"]]
    try:
        made = make_certs(Path(args.directory), names, args.days)
    except CertError as e:
        print(f"vpm: error: {e}", file=sys.stderr)
        return 2
    print(
        f"vpm: wrote a run CA and {len(made)} certificates to {args.directory} "
        f"({', '.join(made)}); keys are mode 0600. Give each machine ca.pem, names.json and the "
        "key and certificate of each process it runs."
    )
    return 0


# --- emulate: many hosts on this machine ----------------------------------------------------------


def _emulate_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arguments(parser)
    parser.add_argument("--hosts", type=int, metavar="N", help="emulated hosts h0..h{N-1}")
    parser.add_argument(
        "--placement", metavar="FILE", help='TOML: host = ["agent", ...] (default round-robin)'
    )
    parser.add_argument(
        "--partition",
        action="append",
        default=[],
        metavar="HOST:FROM:TICKS",
        help="cut HOST off the network at tick FROM for TICKS ticks; repeatable",
    )
    parser.add_argument(
        "--kill-host",
        action="append",
        default=[],
        metavar="HOST:AT:RESTART_AFTER",
        help="SIGKILL every process of HOST at tick AT, start it again RESTART_AFTER ticks "
        "later (vpm host; on h0, the world's host, vpm run --resume); repeatable",
    )
    parser.add_argument("--delay", metavar="MS", help=argparse.SUPPRESS)
    parser.add_argument("--loss", metavar="P", help=argparse.SUPPRESS)
    parser.add_argument(
        "--cleanup", action="store_true", help="remove what a killed emulation left, and exit"
    )
    add_live_arguments(parser)
    add_secure_arguments(parser, listens=False)
    add_trace_argument(parser)


def _emulate(args: argparse.Namespace) -> int:
    from deploy.runtime import emulate as em
    from deploy.runtime.child import agent_names
    from deploy.runtime.faults import FaultError, parse_kill, parse_partition
    from deploy.runtime.netns import NetnsError, check_support, cleanup_leftovers

    def fail(text: str, code: int = 2) -> int:
        print(f"vpm: error: {text}", file=sys.stderr)
        return code

    if args.cleanup:
        try:
            check_support()
        except NetnsError as e:
            return fail(str(e))
        removed = cleanup_leftovers()
        print(
            f"vpm: removed {len(removed)} leftovers"
            + (f": {', '.join(removed)}" if removed else "")
        )
        return 0
    if args.delay is not None or args.loss is not None:
        return fail(
            "--delay/--loss: this kernel has no sch_netem, so links cannot be shaped; loss "
            "between robots is the radio's job (radio.loss)"
        )
    if args.hosts is None or args.hosts < 1:
        return fail("--hosts: expected the number of emulated hosts, at least 1")
    overrides = _overrides(args)
    sc = load_scenario(args.scenario, overrides)
    hosts = em.host_names(args.hosts)
    try:
        faults = tuple(parse_partition(p) for p in args.partition)
        faults += tuple(parse_kill(k) for k in args.kill_host)
        placement = None
        if args.placement:
            placement = em.read_placement(Path(args.placement), agent_names(sc), hosts)
        params = em.EmulateParams(
            args.hosts,
            faults,
            placement,
            args.rate,
            args.deadline,
            not args.no_progress,
            args.secure,
            args.on_fault,
            _live_url(args),
            args.trace,
        )
        out = _out_dir(args, sc)
        print(
            f"vpm: emulating {sc.name} (seed {sc.seed}, {sc.ticks} ticks) on {args.hosts} hosts",
            flush=True,
        )
        summary = em.emulate(sc, args.scenario, overrides, out, params)
    except (NetnsError, FaultError, em.PlacementError) as e:
        return fail(str(e))
    except em.EmulationError as e:
        return fail(str(e), 1)
    except KeyboardInterrupt:
        print("vpm: interrupted; every namespace, link and process was removed", file=sys.stderr)
        return 130
    _report(summary, out, [out / "hosts" / host["name"] for host in summary["hosts"]])
    for host in summary["hosts"]:
        print(
            f"vpm:   {host['name']} {host['address']:<12} sent {host['bytes_sent']:>10} B  "
            f"received {host['bytes_received']:>10} B  {', '.join(host['processes'])}"
        )
    return 0


# --- diff -----------------------------------------------------------------------------------------


def _diff_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "runs",
        nargs=2,
        metavar="RUN",
        type=Path,
        help="two run folders (summary.json and run.rrd), or two .rrd files",
    )
    parser.add_argument("--json", action="store_true", help="print the differences as JSON")


def _diff(args: argparse.Namespace) -> int:
    """Exit 0 when the two are the same run, 1 when they differ, 2 when they cannot be compared."""
    from deploy.output.diff import DiffError, diff_runs

    for path in args.runs:
        if not path.exists():
            print(f"vpm: error: {path}: no such run folder or recording", file=sys.stderr)
            return 2
    try:
        found = diff_runs(*args.runs)
    except DiffError as e:
        print(f"vpm: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(found.to_json(), indent=2) if args.json else found)
    return 0 if found.same else 1


# --- replay ---------------------------------------------------------------------------------------


def _replay_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "recordings",
        nargs="+",
        metavar="RUN.rrd",
        help="a recording written by vpm run; with two or more, they open beside a comparison "
        "of their average latency per tick (from the summary.json beside each)",
    )
    parser.add_argument("--web", action="store_true", help="open the viewer in a browser")
    parser.add_argument(
        "--save",
        metavar="FILE.rrd",
        type=Path,
        help="with two or more runs: write the comparison here and open nothing",
    )


def _replay(args: argparse.Namespace) -> int:
    from deploy.output.net import rerun_binary

    paths = [Path(p) for p in args.recordings]
    for path in paths:
        if not path.is_file():
            print(f"vpm: error: {path}: no such recording", file=sys.stderr)
            return 2
    if args.save and len(paths) < 2:
        print("vpm: error: --save writes a comparison: give two or more runs", file=sys.stderr)
        return 2
    viewer = rerun_binary()
    if viewer is None and not args.save:
        print(
            "vpm: error: the rerun viewer is not installed (pip install rerun-sdk)", file=sys.stderr
        )
        return 2
    with tempfile.TemporaryDirectory(prefix="vpm-compare-") as tmp:
        opened = [str(p) for p in paths]
        if len(paths) > 1:
            from deploy.output.compare import CompareError, write_comparison

            target = args.save or Path(tmp) / "compare.rrd"
            try:
                labels = write_comparison(paths, target)
            except CompareError as e:
                print(f"vpm: error: {e}", file=sys.stderr)
                return 2
            print(f"vpm: comparing {'; '.join(labels)}", flush=True)
            if args.save:
                print(f"vpm: wrote {target}")
                return 0
            opened.append(str(target))
        return subprocess.call([viewer, *(["--web-viewer"] if args.web else []), *opened])


# --- experiment, train-uav: modules written elsewhere, imported only when asked for ---------------

EXPERIMENTS = {"horizon": "deploy.experiments.horizon", "uav": "deploy.experiments.uav"}


def _delegate(module_name: str, prog: str, argv: Sequence[str]) -> int:
    """Import `module_name` now, let it add its arguments, parse `argv` and call its main."""
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name != module_name:
            raise
        print(f"vpm: error: {prog} is not available ({module_name} is missing)", file=sys.stderr)
        return 2
    parser = argparse.ArgumentParser(prog=prog)
    module.add_arguments(parser)
    try:
        args = parser.parse_args(list(argv))
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else 2
    return module.main(args) or 0


def _experiment_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", metavar="NAME", help=f"one of: {', '.join(EXPERIMENTS)}")
    parser.add_argument("args", nargs=argparse.REMAINDER, help="the experiment's own arguments")


def _experiment(args: argparse.Namespace) -> int:
    if args.name not in EXPERIMENTS:
        print(
            f"vpm: error: unknown experiment {args.name!r} (known: {', '.join(EXPERIMENTS)})",
            file=sys.stderr,
        )
        return 2
    return _delegate(EXPERIMENTS[args.name], f"vpm experiment {args.name}", args.args)


def _train_uav_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("args", nargs=argparse.REMAINDER, help="see vpm train-uav -- --help")


def _train_uav(args: argparse.Namespace) -> int:
    return _delegate("deploy.experiments.train_uav", "vpm train-uav", args.args)


# --- bench ----------------------------------------------------------------------------------------


def _bench_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", metavar="NAME", help="which benchmark")
    parser.add_argument("args", nargs=argparse.REMAINDER, help="passed on to the benchmark")


def _bench(args: argparse.Namespace) -> int:
    from deploy import bench

    return bench.main(args.name, args.args) or 0


COMMANDS: tuple[Command, ...] = (
    Command("run", "run a scenario, distributed (default) or in-process", _run_arguments, _run),
    Command("world", "serve a run's world for agents on other hosts", _world_arguments, _world),
    Command("host", "run some of a run's agents on this machine", _host_arguments, _host),
    Command("emulate", "run across emulated hosts, with faults", _emulate_arguments, _emulate),
    Command("certs", "make a secure run's CA and certificates", _certs_arguments, _certs),
    Command("trace", "say where a traced run's ticks went", _trace_arguments, _trace),
    Command(
        "check", "validate a scenario, build its map and describe it", _check_arguments, _check
    ),
    Command("render", "draw a scenario's start as a PNG", _render_arguments, _render),
    Command("replay", "open a recording in the Rerun viewer", _replay_arguments, _replay),
    Command(
        "diff", "say whether two runs are the same run, or how they differ", _diff_arguments, _diff
    ),
    Command("experiment", "reproduce a figure of the paper", _experiment_arguments, _experiment),
    Command("train-uav", "train the UAV's PPO policy", _train_uav_arguments, _train_uav),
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
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["train-uav"]:  # its --help is the module's, not ours
        return _delegate("deploy.experiments.train_uav", "vpm train-uav", argv[1:])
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
