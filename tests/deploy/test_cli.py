"""The vpm command line, called in-process (and once as a real process)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

from deploy.cli import main  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_check_good_scenario(capsys):
    assert main(["check", "paper-ugv"]) == 0
    out = capsys.readouterr().out
    assert "50 x 50" in out and "ugvs      5" in out and "tq 30" in out
    assert "uav       on" in out and "500 ticks" in out


def test_check_with_set(capsys):
    assert main(["check", "paper-ugv", "--set", "ugv.tq=20", "--set", "uav.enabled=false"]) == 0
    out = capsys.readouterr().out
    assert "tq 20" in out and "uav       off" in out


def test_check_broken_scenario_file(tmp_path, capsys):
    path = tmp_path / "broken.toml"
    path.write_text('name = "broken"\n[ugv]\ntq = 5\n')
    assert main(["check", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("vpm: error: broken.toml: ugv.tq: expected an integer >= tp (10)")


def test_check_bad_set(capsys):
    assert main(["check", "paper-ugv", "--set", "ugv.colour=red"]) == 2
    assert capsys.readouterr().err.startswith(
        "vpm: error: paper-ugv.toml: --set ugv.colour: unknown"
    )


def test_check_bad_map_file(tmp_path, capsys):
    (tmp_path / "bad.map").write_text("type octile\nheight x\n")
    (tmp_path / "s.toml").write_text('name = "s"\n[map]\nfile = "bad.map"\n')
    assert main(["check", str(tmp_path / "s.toml")]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("vpm: error: ") and "bad.map" in lines[0]


def test_check_unknown_scenario(capsys):
    assert main(["check", "no-such-scenario"]) == 2
    assert "paper-ugv" in capsys.readouterr().err


def test_usage_error_returns_2(capsys):
    assert main([]) == 2
    assert main(["check"]) == 2


def test_render_writes_png(tmp_path, capsys):
    out = tmp_path / "pictures" / "ugv.png"
    assert main(["render", "paper-ugv", "--out", str(out), "--set", "ugv.count=3"]) == 0
    assert out.read_bytes()[:8] == PNG_MAGIC and out.stat().st_size > 10_000
    assert str(out) in capsys.readouterr().out


def test_render_bad_scenario(tmp_path, capsys):
    assert main(["render", "paper-ugv", "--out", str(tmp_path / "x.png"), "--set", "seed=-1"]) == 2
    assert "--set seed" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


def test_bench_dispatches(monkeypatch):
    import types

    seen = {}
    fake = types.ModuleType("deploy.bench")
    fake.main = lambda name, args: seen.update(name=name, args=args) or 0
    monkeypatch.setitem(sys.modules, "deploy.bench", fake)
    monkeypatch.setattr("deploy.bench", fake, raising=False)
    assert main(["bench", "visibility", "--repeat", "3"]) == 0
    assert seen == {"name": "visibility", "args": ["--repeat", "3"]}


def _vpm_command() -> list[str]:
    script = Path(sys.executable).with_name("vpm")
    return [str(script)] if script.exists() else [sys.executable, "-m", "deploy.cli"]


@pytest.mark.timeout(120)
def test_vpm_check_as_a_process():
    env = {**os.environ, "MPLBACKEND": "Agg"}
    done = subprocess.run(
        [*_vpm_command(), "check", "paper-ugv"],
        capture_output=True,
        text=True,
        timeout=100,
        env=env,
    )
    assert done.returncode == 0, done.stderr
    assert "paper-ugv" in done.stdout and "50 x 50" in done.stdout


def test_a_benchmark_whose_optional_dependency_is_missing_says_which_extra(monkeypatch, capsys):
    import importlib

    from deploy import bench

    def missing(name):
        raise ModuleNotFoundError("No module named 'gymnasium'", name="gymnasium")

    monkeypatch.setattr(importlib, "import_module", missing)
    assert bench.main("marl", []) == 2  # the benchmark's extra, not the module's (rl)
    err = capsys.readouterr().err
    assert "needs gymnasium" in err and "pip install -e '.[marl]'" in err
