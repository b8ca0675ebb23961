"""Suite-wide set-up: the tests, and every process they start, keep their temporary files in a
folder of the session's own (under pytest's basetemp), so whatever one leaves behind is gone with
the session's folder, not left in the machine's temp folder. Zenoh's shared-memory files, which
it keeps in /dev/shm whatever the temp folder, are removed at the session's end."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

SHM = Path("/dev/shm")


@pytest.fixture(scope="session", autouse=True)
def session_temp(tmp_path_factory):
    temp = tmp_path_factory.mktemp("temp")  # basetemp itself is made in the machine's temp folder
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TMPDIR", str(temp))
        mp.setattr(tempfile, "tempdir", None)  # read TMPDIR again
        yield temp


def _held_in_shm() -> set[str]:
    """Paths under /dev/shm that another live process maps or holds open (this one's are the
    session's own: its Zenoh sessions keep their segments mapped until the process exits)."""
    held = set()
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            for line in (proc / "maps").read_text().splitlines():
                if " /dev/shm/" in line:
                    held.add(line.split(None, 5)[-1].removesuffix(" (deleted)"))
            for fd in (proc / "fd").iterdir():
                target = os.readlink(fd)
                if target.startswith("/dev/shm/"):
                    held.add(target)
        except OSError:  # gone meanwhile, or not ours to read
            continue
    return held


@pytest.fixture(scope="session", autouse=True)
def zenoh_shm_swept():
    """A Zenoh session with its shared-memory transport on (Zenoh's default: `vpm bench shm`
    and the tests' own plain sessions; a run's are off) makes a file in /dev/shm, and leaves it
    for the next Zenoh process to sweep once its own process is gone: with every session on, a
    session of the suite left 11-23 files (25-166 MB) there. Those that appeared during the
    session and no live process holds go with it."""
    before = set(SHM.glob("*.zenoh")) if SHM.is_dir() else set()
    yield
    if SHM.is_dir():
        held = _held_in_shm()
        for path in set(SHM.glob("*.zenoh")) - before:
            if str(path) not in held:
                path.unlink(missing_ok=True)
