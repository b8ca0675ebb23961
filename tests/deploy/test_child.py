"""What every child process shares (deploy/runtime/child.py): the profile hook and /proc reading."""

from __future__ import annotations

import os
import pstats

import pytest

from deploy.runtime.child import PROFILE_ENV, cpu_state, run_main


def _work(n: int, fail: bool = False) -> int:
    if fail:
        raise RuntimeError("boom")
    return sum(range(n)) % 7


def test_run_main_profiles_into_the_folder_only_when_asked(tmp_path, monkeypatch):
    monkeypatch.delenv(PROFILE_ENV, raising=False)
    assert run_main(_work, "plain", 1000) == _work(1000)
    monkeypatch.setenv(PROFILE_ENV, str(tmp_path / "prof"))
    assert run_main(_work, "world_main", 1000) == _work(1000)
    (path,) = (tmp_path / "prof").iterdir()
    assert path.name == f"world_main-{os.getpid()}.prof"
    assert any(name == "_work" for _, _, name in pstats.Stats(str(path)).stats)
    with pytest.raises(RuntimeError):  # a main that raises still leaves its profile
        run_main(_work, "again", 10, fail=True)
    assert len(list((tmp_path / "prof").iterdir())) == 2


def test_cpu_state_reads_this_process_and_knows_a_gone_one():
    state, ticks = cpu_state(os.getpid())
    assert state in ("R", "S") and ticks is not None and ticks >= 0
    assert cpu_state(2**22 + 12345) == (None, None)
