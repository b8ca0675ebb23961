"""Runs a sweep's independent episodes (here, on a local process pool or on a Dask cluster) into a
resumable CSV.

An experiment describes its sweep as a `Sweep`: the CSV's key columns (which episode) and value
columns (its result), one job per episode (its key values), a module-level function
`fn(shared, job) -> values` and the `shared` data every episode needs (shipped once per worker).
`run_sweep` runs the jobs a `Backend` says where, appends each row to OUT/NAME.csv as it arrives
(so a sweep stopped for any reason can go on with `--resume OUT`), and at the end rewrites the CSV
in the jobs' order: since each episode is a pure function of its job and `shared`, the file is
byte-identical whichever backend ran it, in whatever order the episodes finished.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import fcntl
import hashlib
import importlib
import io
import json
import logging
import os
import re
import shutil
import signal
import socket
import stat
import sys
import tempfile
import threading
import time
import traceback
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from deploy.scenario.plugins import import_plugin_module

# Where a `--cluster local` sweep's scheduler and workers listen: this machine only.
LOCAL_HOST = "127.0.0.1"
DEFAULT_CONNECT_TIMEOUT = 10.0
# The packages whose code and data decide an episode's result (fingerprinted on every worker).
_PACKAGES = ("agents", "comms", "deploy", "world")
_FINGERPRINTED = (".py", ".pt", ".toml", ".map")
log = logging.getLogger(__name__)


class SweepError(Exception):
    """A sweep that cannot go on, in one line for the user; `code` is the exit status."""

    def __init__(self, message: str, code: int = 2, detail: str = "") -> None:
        super().__init__(message)
        self.code = code
        self.detail = detail  # a worker's traceback, kept out of the one line


class EpisodeFailed(Exception):
    """Raised where an episode ran: its error in one line, the worker, and the traceback."""

    def __init__(self, where: str, error: str, detail: str = "") -> None:
        super().__init__(where, error, detail)  # args, so it pickles back from a worker
        self.where, self.error, self.detail = where, error, detail


# --- Where episodes run ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Backend:
    """Where a sweep's episodes run: serially here (workers=1), on a local process pool of
    `workers`, or on a Dask cluster (`cluster`: "local", "local:N" or a scheduler address)."""

    workers: int = 1
    cluster: str | None = None
    connect_timeout: float = DEFAULT_CONNECT_TIMEOUT
    # The local pool's processes: spawned, as a fork after numba's OpenMP threads (a serial run
    # in this process), torch's or a Dask client's have started can crash or hang the child.
    start_method: str = "spawn"

    def describe(self) -> str:
        if self.cluster is not None:
            return f"Dask cluster {self.cluster}"
        return "this process" if self.workers <= 1 else f"{self.workers} local processes"


def parse_cluster(text: str) -> str:
    """`--cluster`'s value, checked: "local", "local:N" (N >= 1) or a scheduler address; a bare
    "host:port" is taken as tcp://host:port. Raises SweepError with the usage."""
    text = text.strip()
    if text == "local":
        return text
    if text.startswith("local:"):
        n = text.partition(":")[2]
        if n.isdigit() and int(n) >= 1:
            return f"local:{int(n)}"
    elif re.fullmatch(r"[a-z][a-z0-9+.-]*://\S+", text):
        return text
    elif re.fullmatch(r"[\w.-]+:\d+|\[[0-9a-fA-F:]+\]:\d+", text):
        return f"tcp://{text}"
    raise SweepError(
        f"--cluster {text!r}: expected a Dask scheduler address (tcp://host:8786) or local[:N]"
    )


def add_seed_start_argument(parser: argparse.ArgumentParser) -> None:
    """--seed-start K: the sweep's seeds are K .. K + seeds - 1."""
    parser.add_argument(
        "--seed-start",
        type=int,
        default=0,
        metavar="K",
        help="first seed (default 0): seeds K..K+seeds-1, e.g. ones nothing was tuned on",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options every sweep shares: --cluster, --connect-timeout and --resume."""
    parser.add_argument(
        "--cluster",
        metavar="ADDRESS",
        default=None,
        help="run every episode on a Dask scheduler at ADDRESS (tcp://host:8786), or on local[:N] "
        "workers started for this sweep (default N: all cores); see docs/experiments.md",
    )
    parser.add_argument(
        "--connect-timeout",
        type=float,
        default=DEFAULT_CONNECT_TIMEOUT,
        metavar="S",
        help=f"give up on an unreachable --cluster after S seconds (default {DEFAULT_CONNECT_TIMEOUT:g})",
    )
    parser.add_argument(
        "--resume",
        type=Path,
        metavar="OUT",
        default=None,
        help="go on with the sweep in folder OUT: run only the episodes its CSV lacks",
    )


def backend_from_args(args: argparse.Namespace, default_workers: int) -> Backend:
    """The backend `--workers` and `--cluster` ask for (None for --workers: `default_workers`)."""
    if args.cluster is not None and args.workers is not None:
        raise SweepError(
            "--workers and --cluster do not combine: --cluster local:K starts K local Dask "
            "workers, and a scheduler's workers are its own"
        )
    if args.connect_timeout <= 0:
        raise SweepError(f"--connect-timeout: expected seconds > 0, got {args.connect_timeout:g}")
    workers = default_workers if args.workers is None else args.workers
    if workers < 1:
        raise SweepError(f"--workers: expected at least 1, got {workers}")
    cluster = None if args.cluster is None else parse_cluster(args.cluster)
    return Backend(workers, cluster, args.connect_timeout)


def out_from_args(args: argparse.Namespace, default: Path) -> tuple[Path, bool]:
    """The output folder and whether to resume it: --resume OUT is --out OUT, continued."""
    if args.resume is None:
        return (args.out if args.out is not None else default), False
    if args.out is not None and Path(args.out).resolve() != Path(args.resume).resolve():
        raise SweepError(f"--out {args.out} and --resume {args.resume} name different folders")
    return Path(args.resume), True


# --- What runs where an episode runs ---------------------------------------------------------------

# A Dask worker may run several threads; the numba kernels are parallel already, so one episode
# at a time per process keeps its cores for numba and the kernels' thread pool uncontended.
_EPISODE_LOCK = threading.Lock()
_POOL_SHARED: Any = None  # a local pool worker's copy of the sweep's shared data


def code_digest() -> str:
    """A fingerprint of the code and data that decide an episode, as they are on disk now: every
    .py (and shipped policy, scenario and map) of vpm's packages, and the numpy, numba and Python
    versions. Read afresh each time (a few MB), so that a check compares like moments."""
    import numba
    import numpy

    h = hashlib.sha256()
    for name in _PACKAGES:
        root = Path(importlib.import_module(name).__file__).parent
        for path in sorted(root.rglob("*")):
            if path.suffix in _FINGERPRINTED and "__pycache__" not in path.parts:
                h.update(f"{name}/{path.relative_to(root).as_posix()}\0".encode())
                h.update(hashlib.sha256(path.read_bytes()).digest())
    py = ".".join(map(str, sys.version_info[:2]))
    h.update(f"numpy {numpy.__version__} numba {numba.__version__} python {py}".encode())
    return h.hexdigest()


# Where workers unpack what a sweep ships by value (its map, a policy file), one folder per content
# digest: under the temp folder, private to the user (see `unpacked`).
FILES_ROOT = "vpm-sweep-files-{uid}"
MANIFEST = ".manifest.json"  # in each unpacked folder: every file's sha256, written last
LOCK = ".lock"  # in the root: held while a folder is filled or mended
_filling = threading.local()  # `now`: this thread is running a fill (see unpacked)
_LEFTOVER_S = 3600.0  # a scratch or stale folder this old was left by a process that was killed
_PRIVATE: list[tempfile.TemporaryDirectory] = []  # this process's own folders (see _files_root)


def _files_root() -> Path:
    """This user's folder of unpacked sweep files, made private (0700) if new. One that is a link,
    another user's, or open to others is not used (its contents would be run as given): this
    process then unpacks into a private folder of its own, removed when it exits."""
    root = Path(tempfile.gettempdir()) / FILES_ROOT.format(uid=os.getuid())
    with contextlib.suppress(FileExistsError):
        root.mkdir(mode=0o700)
    st = os.lstat(root)
    if stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid() and not st.st_mode & 0o077:
        return root
    if not _PRIVATE:
        log.warning("%s is not a private folder of this user: unpacking into one of this process, "
                    "which a killed process leaves behind (set TMPDIR to a folder of your own to "
                    "share one between processes)", root)  # fmt: skip
        _PRIVATE.append(tempfile.TemporaryDirectory(prefix="vpm-sweep-files-"))
    return Path(_PRIVATE[0].name)


def _digests(folder: Path) -> dict[str, str]:
    """Every file under `folder` but the manifest, by its path there: its sha256."""
    return {
        path.relative_to(folder).as_posix(): hashlib.sha256(path.read_bytes()).hexdigest()
        for path in sorted(folder.rglob("*"))
        if path.is_file() and path.name != MANIFEST
    }


def _whole(folder: Path) -> bool:
    """Whether `folder` holds what its manifest says, byte for byte (a temp cleaner may have
    taken some of it since)."""
    try:
        return json.loads((folder / MANIFEST).read_text()) == _digests(folder)
    except (OSError, ValueError):
        return False


def _sweep_leftovers(root: Path) -> None:
    """Remove scratch and stale folders that killed processes left behind."""
    for path in [*root.glob(".unpacking-*"), *root.glob(".stale-*")]:
        with contextlib.suppress(OSError):
            if time.time() - path.lstat().st_mtime > _LEFTOVER_S:
                shutil.rmtree(path)


def unpacked(digest: str, fill: Callable[[Path], None]) -> Path:
    """The folder holding what `fill(folder)` writes for content `digest` (a sha256, in hex),
    made once per machine and user and shared by every process that asks for the same digest: a
    sweep's workers, and later sweeps of the same scenario.

    A folder per process (a TemporaryDirectory) was removed only when its process exited cleanly,
    which a Dask worker does not, and a killed one never does: every worker of every sweep left
    one behind. `fill` writes into a fresh private folder, which gets a manifest of its files'
    digests and is then renamed into place, so no process sees a half-written one; processes fill
    one at a time, and one that waited takes what the first made. A folder found damaged (its files
    no longer what its manifest says: a temp cleaner's doing) is moved aside and filled again. The
    manifest checks a folder against itself, not against `digest`: the root is private to the user.
    What is left is one folder per distinct content, in the temp folder."""
    if not re.fullmatch(r"[0-9a-f]{64}", digest):
        raise ValueError(f"expected a sha256 in hex, got {digest!r}")
    root = _files_root()
    final = root / digest
    if final.is_dir() and _whole(final):
        return final
    if getattr(_filling, "now", False):  # the lock below is taken per open: it would wait for ever
        raise RuntimeError("a fill given to unpacked must not call unpacked")
    # Filling and repairing hold the root's lock file (the kernel lets go of it for a killed
    # holder; a regular file opened for writing, which NFS's emulation of flock needs): two
    # processes that both found a folder damaged would otherwise each move the other's new copy
    # aside.
    lock = os.open(root / LOCK, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX)
        except OSError as e:  # a filesystem without locks: as before them, a race at worst
            log.warning("cannot lock %s (%s): unpacking without the lock", root / LOCK, e)
        if final.is_dir() and _whole(final):  # made (or mended) while this process waited
            return final
        _sweep_leftovers(root)
        if final.is_dir():
            log.warning("%s is not whole any more: unpacking it again", final)
            stale = tempfile.mkdtemp(prefix=".stale-", dir=root)
            os.rename(final, stale)  # onto the empty folder just made
            shutil.rmtree(stale, ignore_errors=True)
        scratch = Path(tempfile.mkdtemp(prefix=".unpacking-", dir=root))
        try:
            _filling.now = True
            try:
                fill(scratch)
            finally:
                _filling.now = False
            (scratch / MANIFEST).write_text(json.dumps(_digests(scratch)))
            os.rename(scratch, final)
        except OSError:
            if not (final.is_dir() and _whole(final)):  # not a process that took no lock first
                raise
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
        return final
    finally:
        os.close(lock)  # and with it the lock


def _where() -> str:
    """This process, as an error message should name it: a Dask worker's address and host."""
    if "distributed" in sys.modules:
        from distributed import get_worker

        with contextlib.suppress(ValueError):
            return f"worker {get_worker().address} (host {socket.gethostname()})"
    return f"process {os.getpid()} on {socket.gethostname()}"


def _one_line(e: BaseException) -> str:
    return f"{type(e).__name__}: {' '.join(str(e).split())}"


def _run_one(
    fn: Callable[[Any, Any], Mapping[str, Any]], shared: Any, job: Any, one_thread: bool
) -> tuple[Mapping[str, Any], float, str]:
    """One episode: its values, wall seconds and where it ran; any error as EpisodeFailed."""
    with _EPISODE_LOCK:
        where = _where()
        if one_thread:
            # Workers already run in parallel: one numba thread each keeps the cores from
            # oversubscribing (the kernels' results do not depend on their thread count).
            import numba

            numba.set_num_threads(1)
        t0 = time.perf_counter()
        try:
            values = fn(shared, job)
        except Exception as e:  # a plug-in runs arbitrary code: report whatever it raised
            raise EpisodeFailed(where, _one_line(e), traceback.format_exc()) from None
        return values, time.perf_counter() - t0, where


def _pool_init(shared: Any) -> None:
    global _POOL_SHARED
    _POOL_SHARED = shared


def _pool_one(fn: Callable, job: Any) -> tuple[Mapping[str, Any], float, str]:
    return _run_one(fn, _POOL_SHARED, job, True)


def _identity(value: Any) -> Any:
    return value


def _worker_report(modules: Sequence[str]) -> dict[str, Any]:
    """Run on each Dask worker before a sweep: its host, code digest and the plug-in
    modules it cannot import (name -> error)."""
    failed = {}
    for name in modules:
        try:
            import_plugin_module(name)  # as every episode will: the working directory first
        except Exception as e:  # an import runs arbitrary code: report whatever it raised
            failed[name] = _one_line(e)
    return {"host": socket.gethostname(), "code": code_digest(), "failed": failed}


Done = tuple[int, Mapping[str, Any], float, str]  # job index, values, wall seconds, where
Job = tuple[int, Any]  # its index in the sweep, and the job


class _Serial:
    """Every episode in this process, one after another."""

    def __init__(self, shared: Any) -> None:
        self.shared = shared

    def run(self, fn: Callable, jobs: Sequence[Job], describe: Callable) -> Iterator[Done]:
        for index, job in jobs:
            try:
                values, wall, where = _run_one(fn, self.shared, job, False)
            except EpisodeFailed as e:
                raise SweepError(
                    f"episode {describe(job)} failed: {e.error}", detail=e.detail
                ) from None
            yield index, values, wall, where

    def close(self) -> None:
        pass


class _Pool:
    """A local process pool of `backend.workers`."""

    def __init__(self, backend: Backend, shared: Any) -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        context = mp.get_context(backend.start_method)
        self.pool = ProcessPoolExecutor(
            backend.workers, mp_context=context, initializer=_pool_init, initargs=(shared,)
        )

    def run(self, fn: Callable, jobs: Sequence[Job], describe: Callable) -> Iterator[Done]:
        from concurrent.futures import as_completed
        from concurrent.futures.process import BrokenProcessPool

        futures = {self.pool.submit(_pool_one, fn, job): (index, job) for index, job in jobs}
        try:
            for future in as_completed(futures):
                index, job = futures[future]
                try:
                    values, wall, where = future.result()
                except EpisodeFailed as e:
                    raise SweepError(
                        f"episode {describe(job)} failed in {e.where}: {e.error}", detail=e.detail
                    ) from None
                except BrokenProcessPool:
                    # A local pool cannot retry: it breaks whole when any one process dies.
                    raise SweepError(
                        f"a local worker process died (killed, or out of memory?) with episode "
                        f"{describe(job)} unfinished; a local pool cannot retry, --cluster "
                        "local:N can"
                    ) from None
                yield index, values, wall, where
        finally:
            for future in futures:
                future.cancel()

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class _Dask:
    """A Dask cluster: a scheduler at an address, or a LocalCluster started for the sweep."""

    def __init__(self, backend: Backend, shared: Any, modules: Sequence[str], name: str) -> None:
        import distributed

        self.address = backend.cluster
        self.name = name
        self._config = contextlib.ExitStack()
        if _is_local(self.address):
            self._config.enter_context(nannies_kept())
        try:
            self.client, self.cluster = _connect(backend)
        except BaseException:
            self._config.close()
            raise
        try:
            _check_workers(self.client, self.address, modules)
            self.token = uuid.uuid4().hex[:8]
            # The shared data as a task, not scattered data: if every worker holding it dies,
            # the scheduler recomputes it instead of failing the episodes that need it.
            self.shared = self.client.submit(
                _identity, shared, key=f"{name}-shared-{self.token}", pure=False
            )
        except BaseException:
            self.close()
            raise
        self.distributed = distributed

    def run(self, fn: Callable, jobs: Sequence[Job], describe: Callable) -> Iterator[Done]:
        futures = {
            self.client.submit(
                _run_one,
                fn,
                self.shared,
                job,
                True,
                key=f"{self.name}-episode-{index}-{self.token}",
                pure=False,
                retries=0,  # an exception is deterministic; Dask itself retries a dead worker's
            ): (index, job)
            for index, job in jobs
        }
        try:
            for future in self.distributed.as_completed(futures, loop=self.client.loop):
                index, job = futures[future]
                if future.status == "finished":
                    values, wall, where = future.result()
                    yield index, values, wall, where
                else:
                    raise self._failure(future, describe(job))
        finally:
            with contextlib.suppress(Exception):  # a lost scheduler has nothing left to cancel
                self.client.cancel(list(futures))

    def _failure(self, future, episode: str) -> SweepError:
        if future.status == "cancelled" or self.client.status != "running":
            return SweepError(f"lost the Dask scheduler at {self.address} during the sweep")
        error = future.exception()
        if isinstance(error, EpisodeFailed):
            return SweepError(
                f"episode {episode} failed on {error.where}: {error.error}", detail=error.detail
            )
        if isinstance(error, self.distributed.KilledWorker):
            return SweepError(
                f"episode {episode} killed every worker that ran it, so it was not retried "
                f"further ({_one_line(error)})"
            )
        return SweepError(f"episode {episode} failed on the cluster: {_one_line(error)}")

    def close(self) -> None:
        # Closing the client releases its futures: the scheduler drops what is left of the sweep.
        try:
            with contextlib.suppress(Exception):
                self.client.close()
            if self.cluster is not None:
                with contextlib.suppress(Exception):
                    self.cluster.close()
        finally:
            self._config.close()  # the user's Dask settings back, even after a Ctrl-C here


@contextlib.contextmanager
def open_backend(
    backend: Backend, shared: Any, modules: Sequence[str] = (), name: str = "sweep"
) -> Iterator[_Serial | _Pool | _Dask]:
    """The backend, started (a cluster connected and its workers checked) and closed after;
    `runner.run(fn, jobs, describe)` then yields each (index, job)'s episode as it finishes."""
    if backend.cluster is not None:
        runner: _Serial | _Pool | _Dask = _Dask(backend, shared, modules, name)
    elif backend.workers > 1:
        runner = _Pool(backend, shared)
    else:
        runner = _Serial(shared)
    try:
        yield runner
    finally:
        runner.close()


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    """Start processes that ignore Ctrl-C (they inherit it): a terminal's Ctrl-C reaches the
    whole process group, and the sweep itself should stop its workers, not each one print its
    own KeyboardInterrupt."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be set from the main thread
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


LOST_WORKER_TIMEOUT = "distributed.deploy.lost-worker-timeout"


def nannies_kept() -> contextlib.AbstractContextManager:
    """Dask settings under which a LocalCluster started inside keeps every nanny.

    A LocalCluster closes a worker's nanny for good when, lost-worker-timeout (15 s) after that
    worker was removed, no worker of its name is back. A worker killed again while its nanny
    restarts it (a planner that runs out of memory twice) can fall on that check and leave the
    cluster a worker short for good; here the nannies are meant to restart their workers, so the
    check is put an hour off. The settings are as they were after the block."""
    import dask

    return dask.config.set({LOST_WORKER_TIMEOUT: "1h"})


def _is_local(address: str | None) -> bool:
    """--cluster local or local:N: a LocalCluster started for the sweep."""
    return address is not None and (address == "local" or address.startswith("local:"))


def _connect(backend: Backend):
    """A Dask client for the backend, and the LocalCluster it started (None for an address)."""
    try:
        import distributed
    except ImportError:
        raise SweepError(
            "--cluster needs Dask distributed: pip install 'distributed>=2024.1'"
        ) from None
    address = backend.cluster
    assert address is not None
    if _is_local(address):
        n = int(address.partition(":")[2] or os.cpu_count() or 1)
        with _sigint_ignored():
            cluster = distributed.LocalCluster(
                n_workers=n,
                threads_per_worker=1,
                processes=True,
                host=LOCAL_HOST,
                dashboard_address=None,
                # The workers' own log lines (a failed task, a restarted worker) would interleave
                # with the progress bar; the sweep reports every failure itself, in one line.
                silence_logs=logging.CRITICAL,
            )
        try:
            return distributed.Client(cluster, set_as_default=False), cluster
        except BaseException:
            cluster.close()
            raise
    try:
        client = distributed.Client(address, timeout=backend.connect_timeout, set_as_default=False)
    except OSError:
        raise SweepError(
            f"--cluster {address}: no Dask scheduler answered within "
            f"{backend.connect_timeout:g} s (is `dask scheduler` running there, and its port "
            "reachable from here?)"
        ) from None
    except Exception as e:  # a malformed address, an unknown protocol, a TLS-only scheduler...
        raise SweepError(f"--cluster {address}: cannot connect: {_one_line(e)}") from None
    return client, None


def _check_workers(client, address: str, modules: Sequence[str]) -> None:
    """Fail fast, naming the worker, if one cannot import the sweep's code or plug-ins, or runs
    other code than here; note workers with several threads (one episode at a time each)."""
    if not client.scheduler_info()["workers"]:
        print(f"vpm: waiting for Dask workers to join {address}", file=sys.stderr)
        client.wait_for_workers(1)
    reports = client.run(_worker_report, list(modules), on_error="return")
    code = code_digest()  # just after the workers read theirs
    for worker, report in sorted(reports.items()):
        if isinstance(report, ModuleNotFoundError):
            raise SweepError(
                f"worker {worker} cannot import {report.name!r} (is vpm installed in the "
                "workers' environment?)"
            )
        if isinstance(report, BaseException):
            raise SweepError(f"worker {worker} cannot run vpm's episodes: {_one_line(report)}")
        for module, error in report["failed"].items():
            raise SweepError(
                f"worker {worker} (host {report['host']}) cannot import plug-in module "
                f"{module!r}: {error}"
            )
        if report["code"] != code:
            raise SweepError(
                f"worker {worker} (host {report['host']}) runs other vpm code than this machine "
                f"(code digest {report['code'][:12]} there, {code[:12]} here): its results "
                "would differ; install the same vpm checkout and packages on every worker"
            )
    threads = {w: info["nthreads"] for w, info in client.scheduler_info()["workers"].items()}
    crowded = sorted(w for w, n in threads.items() if n > 1)
    if crowded:
        print(
            f"vpm: note: {len(crowded)} Dask worker(s) have several threads (e.g. {crowded[0]}); "
            "each runs one episode at a time: start workers with --nworkers K --nthreads 1",
            file=sys.stderr,
        )


# --- The sweep and its files -----------------------------------------------------------------------


@dataclass(frozen=True)
class Sweep:
    """A sweep: CSV key columns (job values) and value columns (episode results), as (name, type);
    the jobs in the CSV's order; `fn(shared, job) -> {value column: value}`, a module-level
    function that Dask workers import by name; and `constants`, the settings outside the key that
    decide results, which a resume must share."""

    name: str
    key: tuple[tuple[str, type], ...]
    values: tuple[tuple[str, type], ...]
    jobs: Sequence[Mapping[str, Any]]
    fn: Callable[[Any, Any], Mapping[str, Any]]
    shared: Any
    constants: Mapping[str, Any]
    describe: Callable[[Mapping[str, Any]], str]
    modules: tuple[str, ...] = ()  # plug-in modules every worker must import
    desc: str = ""  # the progress bar's label
    unit: str = "episode"
    types: dict[str, type] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "types", dict(self.key + self.values))

    @property
    def fields(self) -> list[str]:
        return [n for n, _ in self.key + self.values]

    def key_of(self, row: Mapping[str, Any]) -> tuple[str, ...]:
        """An episode's identity, as its key columns read in a CSV."""
        return tuple(str(self.types[n](row[n])) for n, _ in self.key)


def paths(out: Path, name: str) -> dict[str, Path]:
    """A sweep's files under `out`: its results, their timing log and its settings."""
    return {
        "csv": out / f"{name}.csv",
        "timing": out / f"{name}-timing.csv",
        "manifest": out / f"{name}.sweep.json",
    }


TIMING_FIELDS = ("wall_s", "worker")


def _typed(sweep: Sweep, row: Mapping[str, Any]) -> dict[str, Any]:
    return {n: sweep.types[n](row[n]) for n in sweep.fields}


def _write_csv(path: Path, fields: Sequence[str], rows: Sequence[Mapping[str, Any]]) -> None:
    """Replace `path` whole (a reader never sees half a file; a crash leaves the old one)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(fields))
    writer.writeheader()
    writer.writerows(rows)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(buf.getvalue(), newline="")
    os.replace(tmp, path)


def _read_rows(sweep: Sweep, path: Path) -> list[dict[str, Any]]:
    """The complete rows of a (possibly interrupted) results CSV; a last line cut short by a
    crash, or a row that does not parse, is left out (its episode runs again)."""
    with path.open(newline="") as f:
        text = f.read()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    reader = csv.DictReader(io.StringIO(text, newline=""))
    if reader.fieldnames is not None and list(reader.fieldnames) != sweep.fields:
        raise SweepError(
            f"--resume: {path} has columns {reader.fieldnames}, this sweep writes {sweep.fields}"
        )
    rows = []
    for row in reader:
        with contextlib.suppress(KeyError, TypeError, ValueError):
            rows.append(_typed(sweep, row))
    return rows


def _manifest(sweep: Sweep) -> dict[str, Any]:
    # Through JSON, so that tuples and lists compare equal after a round trip.
    return json.loads(json.dumps({"experiment": sweep.name, "constants": dict(sweep.constants)}))


def _resumed(sweep: Sweep, out: Path) -> dict[tuple[str, ...], dict[str, Any]]:
    """The rows already in OUT's CSV, checked against this sweep's settings."""
    files = paths(out, sweep.name)
    if not files["csv"].exists():
        return {}
    try:
        before = json.loads(files["manifest"].read_text())
    except (OSError, ValueError):
        raise SweepError(
            f"--resume {out}: no readable {files['manifest'].name}, so its settings cannot be "
            "checked; start a new sweep in another --out"
        ) from None
    now = _manifest(sweep)
    for name in sorted(set(before.get("constants", {})) | set(now["constants"])):
        was, want = before.get("constants", {}).get(name), now["constants"].get(name)
        if was != want:
            raise SweepError(
                f"--resume {out}: it was swept with {name}={json.dumps(was)}, this sweep has "
                f"{name}={json.dumps(want)}; resume with the same settings, or use a new --out"
            )
    if before.get("code") not in (None, code_digest()):
        print(
            f"vpm: warning: --resume {out}: vpm's code changed since the sweep started; rows "
            "from before and after may not be comparable",
            file=sys.stderr,
        )
    wanted = {sweep.key_of(job) for job in sweep.jobs}
    done: dict[tuple[str, ...], dict[str, Any]] = {}
    for row in _read_rows(sweep, files["csv"]):
        key = sweep.key_of(row)
        if key not in wanted:
            shown = ", ".join(f"{n}={v}" for (n, _), v in zip(sweep.key, key, strict=True))
            raise SweepError(
                f"--resume {out}: its CSV has episodes this sweep lacks ({shown}); resume with "
                "a sweep that includes them, or use a new --out"
            )
        done.setdefault(key, row)
    return done


def run_sweep(
    sweep: Sweep, out: Path, backend: Backend, resume: bool = False, progress: bool = True
) -> list[dict[str, Any]]:
    """Run the episodes OUT/NAME.csv lacks (all of them unless `resume`), appending each row as it
    arrives; returns every row in the jobs' order, as the final CSV then holds them."""
    out = Path(out)
    files = paths(out, sweep.name)
    done = _resumed(sweep, out) if resume else {}
    pending = [(i, job) for i, job in enumerate(sweep.jobs) if sweep.key_of(job) not in done]
    try:
        # The backend first: an unreachable cluster leaves OUT's files as they were.
        with open_backend(backend, sweep.shared, sweep.modules, sweep.name) as runner:
            _start_files(sweep, out, files, done, resume)
            if resume and done:
                print(
                    f"vpm: resuming {out}: {len(done)} of {len(sweep.jobs)} episodes done, "
                    f"{len(pending)} to run",
                    file=sys.stderr,
                )
            _collect(sweep, runner.run(sweep.fn, pending, sweep.describe), files, done, progress)
    except SweepError as e:
        raise SweepError(f"{e}{_saved(sweep, done, out)}", e.code, e.detail) from None
    except KeyboardInterrupt:
        raise SweepError(f"interrupted{_saved(sweep, done, out)}", 130) from None
    rows = [done[sweep.key_of(job)] for job in sweep.jobs]
    _write_csv(files["csv"], sweep.fields, rows)
    return rows


def _start_files(
    sweep: Sweep, out: Path, files: Mapping[str, Path], done: Mapping, resume: bool
) -> None:
    """Write the manifest, and the CSV as far as it goes (rewritten whole, so the rows appended
    next follow complete lines only); the timing log is kept on a resume."""
    out.mkdir(parents=True, exist_ok=True)
    kept = [done[k] for k in (sweep.key_of(job) for job in sweep.jobs) if k in done]
    _write_csv(files["csv"], sweep.fields, kept)
    manifest = {**_manifest(sweep), "code": code_digest()}
    files["manifest"].write_text(json.dumps(manifest, indent=2) + "\n")
    if not (resume and files["timing"].exists()):
        _write_csv(files["timing"], [n for n, _ in sweep.key] + list(TIMING_FIELDS), [])


def _collect(
    sweep: Sweep,
    episodes: Iterator[Done],
    files: Mapping[str, Path],
    done: dict[tuple[str, ...], dict[str, Any]],
    progress: bool,
) -> None:
    """Append each finished episode's row (and its timing) as it arrives, feeding the bar."""
    bar = tqdm(
        total=len(sweep.jobs),
        initial=len(done),
        desc=sweep.desc or sweep.name,
        unit=sweep.unit,
        disable=not progress,
    )
    timing_fields = [n for n, _ in sweep.key] + list(TIMING_FIELDS)
    try:
        with (
            files["csv"].open("a", newline="") as results,
            files["timing"].open("a", newline="") as timing,
            contextlib.closing(episodes),  # stops whatever is still running, on any exit
        ):
            rows_out = csv.DictWriter(results, fieldnames=sweep.fields)
            timing_out = csv.DictWriter(timing, fieldnames=timing_fields)
            for index, values, wall, where in episodes:
                job = sweep.jobs[index]
                row = _typed(sweep, {**job, **values})
                rows_out.writerow(row)
                results.flush()  # on disk before the bar moves: a stop loses no finished episode
                key_columns = {n: row[n] for n, _ in sweep.key}
                timing_out.writerow({**key_columns, "wall_s": round(wall, 4), "worker": where})
                timing.flush()
                done[sweep.key_of(job)] = row
                bar.update(1)
    finally:
        bar.close()


def _saved(sweep: Sweep, done: Mapping, out: Path) -> str:
    if not done:
        return ""
    return (
        f"; {len(done)} of {len(sweep.jobs)} episodes are in {paths(out, sweep.name)['csv']} "
        f"(--resume {out} runs the rest)"
    )


def report_failure(e: SweepError, out: Path | None = None, name: str = "sweep") -> int:
    """Print a SweepError as one line (a worker's traceback goes to OUT/NAME-error.txt)."""
    line = f"vpm: error: {e}"
    if e.detail and out is not None and out.is_dir():
        path = out / f"{name}-error.txt"
        path.write_text(e.detail)
        line += f" (traceback in {path})"
    print(line, file=sys.stderr)
    return e.code
