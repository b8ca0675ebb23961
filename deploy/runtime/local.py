"""The in-process runner: world, agents, radio and recorder in one loop.

Every observation and command goes through the same codec as on the wire, so this run and the
distributed one see identical bytes and produce bit-identical per-tick latency; so does a plug-in
planner's telemetry when the run is recorded, and the recording is made from the decoded copy, as
a distributed run's is (the built-in agents' telemetry is known to pass, and its round trip would
add about 0.15 s to a recorded paper-ugv run of 4-5 s). What an agent sends that the wire would
refuse or cannot carry (a move out of range, a plan that is not a list of cells, a value msgpack
cannot encode, a command for another tick) stops the run with an AgentOutputError naming the agent
and the tick. A distributed run checks a plug-in's output the same way, in the plug-in's process
(agents/process.py), and stops.
"""

from __future__ import annotations

import contextlib
import queue
import signal
import threading
import time
import types
from collections.abc import Iterator, Sequence
from pathlib import Path

from tqdm import tqdm

from agents.base import Agent
from agents.process import on_the_wire
from comms.messages import Command, Observation, Telemetry, decode, encode
from deploy.runtime.child import outside_numba, usable_cores
from deploy.runtime.summary import make_summary, write_summary
from deploy.scenario.config import Scenario


def run_id(sc: Scenario, mode: str) -> str:
    return f"{sc.name}-s{sc.seed}-{mode}"


def _fit_threads() -> int:
    """No more numba threads than the cores this process may use: numba starts one per core of
    the machine, which a container's CPU quota does not lower (results do not depend on it).
    Returns the count."""
    import numba

    cores = usable_cores()
    if numba.get_num_threads() > cores:
        numba.set_num_threads(cores)
    return numba.get_num_threads()


def _threadsafe_numba() -> bool:
    """Whether numba's threading layer lets two threads launch parallel kernels at once (OpenMP
    and TBB do; numba's own workqueue aborts the process)."""
    import numba

    numba.get_num_threads()  # (starts the threading layer, which is chosen only then)
    return numba.threading_layer() != "workqueue"


def _interrupt(signum: int, frame: types.FrameType | None) -> None:
    """Ctrl-C as KeyboardInterrupt, but not inside a numba call (`outside_numba`)."""
    if outside_numba(signum, frame):
        raise KeyboardInterrupt


@contextlib.contextmanager
def _interrupts_outside_numba() -> Iterator[None]:
    """Ctrl-C interrupts the run at once, but a kernel running on the main thread first returns
    (deploy.runtime.child.outside_numba). Only Python's own handler is replaced, and only on the
    main thread: an ignored SIGINT (a background job's) or a handler of the caller's stays."""
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    ):
        yield
        return
    signal.signal(signal.SIGINT, _interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)


class Stepper:
    """Every agent's step of a tick, in the order of `names`. The steps that start a VPM agent's
    planning round run in `threads` threads at once, each with one numba thread: a round is
    numba kernels that release the GIL, each agent's state and random generator are its own, and
    the planner's scratch is per thread, so the commands are the same bits as one at a time
    (tested). At 40 UGVs on two cores that took a round start from 0.72-0.78 to 0.69-0.76 s,
    alternated in one process (docs/distributed.md): one agent's serial parts run beside
    another's kernels instead of leaving a core idle. Whole rounds of `threads` plans are
    handed out; a remainder plans afterwards here, with all of numba's threads, so a team of
    five is no slower. The other steps (a few Python calls each: handed to a thread they cost
    more than they take) and every other agent's (the UAV; a plug-in planner's, a user's code,
    not known to be thread-safe) run on the calling thread, meanwhile. With one thread, or
    numba's workqueue layer (which aborts when two threads launch kernels), everything steps on
    the calling thread."""

    def __init__(self, agents: dict[str, Agent], names: Sequence[str], threads: int) -> None:
        from agents.ugv.agent import VPMAgent

        self.agents = agents
        self.names = list(names)
        self._planners = [
            (i, agents[n]) for i, n in enumerate(self.names) if isinstance(agents[n], VPMAgent)
        ]
        self._threads: list[threading.Thread] = []
        self._todo: queue.SimpleQueue = queue.SimpleQueue()
        self._done: queue.SimpleQueue = queue.SimpleQueue()
        if threads > 1 and len(self._planners) > 1 and _threadsafe_numba():
            for k in range(threads):
                worker = threading.Thread(target=self._work, name=f"vpm-step-{k}", daemon=True)
                worker.start()
                self._threads.append(worker)

    def _work(self) -> None:
        import numba

        numba.set_num_threads(1)
        while (job := self._todo.get()) is not None:
            i, obs, out = job
            try:
                out[i] = (True, self.agents[self.names[i]].step(obs))
            except BaseException as e:  # handed to the calling thread
                out[i] = (False, e)
            self._done.put(i)

    def step(self, observations: Sequence[Observation]) -> list:
        """Each agent's output for its observation (`observations` in the order of `names`);
        what a step raised is raised here, the first agent's in that order."""
        if not self._threads:
            return [self.agents[n].step(o) for n, o in zip(self.names, observations, strict=True)]
        planning = [i for i, agent in self._planners if agent.plans(observations[i].tick)]
        # Whole rounds of `threads` plans go to the threads; what is left over would leave
        # threads idle, so it plans afterwards here, with all of numba's threads.
        away = planning[: len(planning) - len(planning) % len(self._threads)]
        after = planning[len(away) :]
        out: list = [None] * len(self.names)
        for i in away:
            self._todo.put((i, observations[i], out))
        for i in sorted(set(range(len(self.names))) - set(planning)):
            self._step_here(i, observations[i], out)
        for _ in away:
            self._done.get()
        for i in after:
            self._step_here(i, observations[i], out)
        for ok, value in out:
            if not ok:
                raise value
        return [value for _, value in out]

    def _step_here(self, i: int, obs: Observation, out: list) -> None:
        try:
            out[i] = (True, self.agents[self.names[i]].step(obs))
        except Exception as e:  # raised by `step`, in agent order
            out[i] = (False, e)

    def close(self) -> None:
        """Stop the threads once the steps they have started end (those not started are
        dropped: after an interrupt, the run is over)."""
        with contextlib.suppress(queue.Empty):
            while True:
                self._todo.get_nowait()
        for _ in self._threads:
            self._todo.put(None)
        for worker in self._threads:
            worker.join()
        self._threads = []


@_interrupts_outside_numba()
def run_inprocess(
    sc: Scenario,
    out_dir: str | Path | None = None,
    progress: bool = True,
    record: bool = True,
    live: str | None = None,
) -> dict:
    """Run a scenario to the end in this process; write run.rrd and summary.json to `out_dir`
    (and stream the recording to the viewer at gRPC URL `live`, if given). A Ctrl-C stops it
    with KeyboardInterrupt, once a kernel running on the main thread has returned."""
    # Imported here: a distributed run's supervisor imports this module but never records, and
    # importing Rerun took 0.3-0.4 s of its start; nor does it need numba, which the team's
    # modules import (agents/params.py).
    from deploy.output.recorder import Recorder
    from deploy.scenario.team import build_team, is_plugin_agent, make_agent, make_lockstep

    t0 = time.perf_counter()
    threads = _fit_threads()
    team = build_team(sc)
    lock = make_lockstep(team)
    agents = {name: make_agent(team, name) for name in lock.names}
    out = Path(out_dir) if out_dir is not None else None
    recorder = None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        if record:
            recorder = Recorder.for_scenario(
                out / "run.rrd",
                run_id(sc, "inprocess"),
                sc,
                team.occupancy,
                lock.names,
                live,
            )
    per_tick: list[float] = []
    plugins = [i for i, n in enumerate(lock.names) if is_plugin_agent(sc, n)]
    report = None
    stepper = Stepper(agents, lock.names, threads)
    startup_s = time.perf_counter() - t0
    bar = tqdm(
        total=sc.ticks, desc=f"{sc.name} in-process", unit="tick", disable=not progress, leave=False
    )
    try:
        for _ in range(sc.ticks):
            shared: dict = {}  # the tick's envelopes, converted once (as the world does)
            observations = [
                decode(encode(lock.observation(name), shared), Observation) for name in lock.names
            ]
            del shared
            commands = {
                name: on_the_wire(output, Command, name, obs.tick, lock.move_limit(name))
                for name, obs, output in zip(
                    lock.names, observations, stepper.step(observations), strict=True
                )
            }
            report = lock.advance(commands)
            per_tick.append(report.avg_latency)
            if recorder is not None:
                telemetry = [agents[n].telemetry() for n in lock.names]
                for i in plugins:
                    telemetry[i] = on_the_wire(
                        telemetry[i], Telemetry, lock.names[i], observations[i].tick
                    )
                recorder.log_tick(report, telemetry)
            bar.update(1)
            bar.set_postfix(latency=f"{report.avg_latency:.3f}", refresh=False)
    finally:
        bar.close()
        stepper.close()
        if recorder is not None:
            recorder.close()
    summary = make_summary(
        sc, "inprocess", per_tick, report, time.perf_counter() - t0, startup_s=round(startup_s, 3)
    )
    if out is not None:
        write_summary(out, summary)
    return summary
