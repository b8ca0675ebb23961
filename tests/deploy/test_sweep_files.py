"""What a sweep ships by value is unpacked once per machine (executor.unpacked): the workers of a
sweep share one folder per content digest, whole or not at all, and leave nothing else behind."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from deploy.experiments import executor
from deploy.experiments.executor import FILES_ROOT, LOCK, MANIFEST, unpacked

# Unpacks the small horizon sweep's scenario (its map shipped by value) in a process of its own,
# as a worker does, prints where the map is and waits to be killed.
WORKER = textwrap.dedent(
    """
    import time
    from deploy.experiments.horizon import _base_scenario, horizon_sweep
    sweep = horizon_sweep("den312d", seeds=1, tqs=(10,), planners=("vpm",), ticks=5)
    print(_base_scenario(sweep.shared).map.file, flush=True)
    time.sleep(60)  # to be killed, as Dask's workers are
    """
)


@pytest.fixture
def temp(tmp_path, monkeypatch) -> Path:
    """A temp folder of this test's own, for this process and the ones it starts."""
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.setattr(tempfile, "tempdir", None)  # read TMPDIR again
    monkeypatch.setattr(executor, "_PRIVATE", [])
    return tmp_path


@contextlib.contextmanager
def _three(temp: Path, *script: str):
    """Three processes of `python -c SCRIPT...` with this test's temp folder, killed and reaped
    however the test ends."""
    env = {**os.environ, "TMPDIR": str(temp)}
    cwd = Path(__file__).resolve().parents[2]
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", *script], env=env, cwd=cwd, stdout=subprocess.PIPE, text=True
        )
        for _ in range(3)
    ]
    try:
        yield procs
    finally:
        for p in procs:
            p.kill()
            p.wait(10)
            p.stdout.close()


def _root(temp: Path) -> Path:
    return temp / FILES_ROOT.format(uid=os.getuid())


D = "ab" * 32  # a digest


def _grid(where: Path) -> None:
    (where / "map.npy").write_bytes(b"grid")


def _counted_grid() -> tuple[Callable[[Path], None], list[Path]]:
    """A fill that writes the grid, and the folders it has been called with."""
    calls: list[Path] = []

    def fill(where: Path) -> None:
        calls.append(where)
        _grid(where)

    return fill, calls


def test_one_folder_per_digest_whole_and_private(temp):
    fill, calls = _counted_grid()
    first = unpacked(D, fill)
    again = unpacked(D, fill)
    assert first == again == _root(temp) / D
    assert len(calls) == 1 and not calls[0].exists()  # filled elsewhere, then renamed into place
    assert (first / "map.npy").read_bytes() == b"grid"
    assert sorted(p.name for p in first.iterdir()) == [MANIFEST, "map.npy"]
    assert sorted(p.name for p in _root(temp).iterdir()) == [LOCK, D]
    assert _root(temp).stat().st_mode & 0o777 == 0o700


def test_a_fill_that_fails_leaves_nothing(temp):
    def fill(where: Path) -> None:
        (where / "half").write_bytes(b"x")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        unpacked(D, fill)
    assert [p.name for p in _root(temp).iterdir()] == [LOCK]


def test_a_copy_renamed_in_first_wins(temp):
    """A copy that lands while this process fills (one that took no lock) is the one used."""

    def fill(where: Path) -> None:
        (where / "map.npy").write_bytes(b"mine")
        other = _root(temp) / D
        other.mkdir()
        _grid(other)
        (other / MANIFEST).write_text(json.dumps({"map.npy": hashlib.sha256(b"grid").hexdigest()}))

    folder = unpacked(D, fill)
    assert (folder / "map.npy").read_bytes() == b"grid"
    assert sorted(p.name for p in _root(temp).iterdir()) == [LOCK, D]


# Mends the folder of digest D, if it needs it, in a process of its own, slowly, counting fills.
MENDER = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from deploy.experiments.executor import unpacked

    def fill(where):
        with open(sys.argv[1], "a") as fills:
            fills.write("fill\\n")
        time.sleep(0.5)
        (where / "map.npy").write_bytes(b"grid")

    folder = unpacked(sys.argv[2], fill)
    print((folder / "map.npy").read_bytes().decode())
    """
)


def test_processes_that_find_one_damaged_folder_mend_it_once(temp):
    """Each found the folder damaged: without the lock each moved the others' new copy aside."""
    folder = unpacked(D, _grid)
    (folder / "map.npy").write_bytes(b"grit")
    fills = temp / "fills.txt"
    with _three(temp, MENDER, str(fills), D) as procs:
        outs = [p.communicate(timeout=60)[0].strip() for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0]
    assert outs == ["grid"] * 3
    assert fills.read_text().splitlines() == ["fill"]
    assert sorted(p.name for p in _root(temp).iterdir()) == [LOCK, D]


def test_a_damaged_folder_is_filled_again(temp):
    fill, calls = _counted_grid()
    folder = unpacked(D, fill)
    (folder / "map.npy").unlink()  # a temp cleaner's doing
    assert unpacked(D, fill) == folder and len(calls) == 2
    assert (folder / "map.npy").read_bytes() == b"grid"
    (folder / "map.npy").write_bytes(b"grit")
    assert unpacked(D, fill) == folder and len(calls) == 3
    assert (folder / "map.npy").read_bytes() == b"grid"
    assert sorted(p.name for p in _root(temp).iterdir()) == [LOCK, D]


def test_what_killed_fills_left_is_swept_once_old(temp):
    _root(temp).mkdir(mode=0o700)
    old, recent = _root(temp) / ".unpacking-old", _root(temp) / ".stale-recent"
    for path in (old, recent):
        path.mkdir()
        (path / "map.npy").write_bytes(b"half")
    os.utime(old, (time.time() - 2 * 3600,) * 2)
    unpacked(D, _grid)
    assert sorted(p.name for p in _root(temp).iterdir()) == [LOCK, ".stale-recent", D]


def test_a_fill_that_calls_unpacked_is_an_error_not_a_hang(temp):
    with pytest.raises(RuntimeError, match="must not call unpacked"):
        unpacked(D, lambda where: unpacked("cd" * 32, _grid))
    unpacked("cd" * 32, _grid)  # and the lock was let go


def test_a_digest_that_is_not_one_is_refused(temp):
    with pytest.raises(ValueError, match="sha256"):
        unpacked("../escape", _grid)
    assert not (temp / "escape").exists()


def test_a_root_others_can_write_is_not_used(temp, caplog):
    _root(temp).mkdir(mode=0o777)
    os.chmod(_root(temp), 0o777)
    folder = unpacked(D, _grid)
    assert not folder.is_relative_to(_root(temp)) and (folder / "map.npy").read_bytes() == b"grid"
    assert folder.parent.stat().st_mode & 0o777 == 0o700
    assert list(_root(temp).iterdir()) == []
    assert "not a private folder" in caplog.text


def test_workers_of_one_sweep_share_one_folder(temp):
    """Three processes unpacking the same spec at once, then killed: one folder, every one reading
    from it. A TemporaryDirectory per process, as before, stayed behind for each of them."""
    with _three(temp, WORKER) as procs:
        maps = {p.stdout.readline().strip() for p in procs}
    assert len(maps) == 1
    (folder,) = (p for p in _root(temp).iterdir() if p.name != LOCK)  # no scratch beside it
    assert Path(maps.pop()).is_relative_to(folder)
    assert sorted(p.name for p in temp.iterdir()) == [_root(temp).name]
