"""Every packaged scenario file is smoke-tested: it loads, builds its map and starts, and draws."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

from deploy.scenario.config import SCENARIO_DIR, load_scenario  # noqa: E402
from deploy.scenario.team import build_map, start_positions  # noqa: E402

SCENARIO_FILES = sorted(SCENARIO_DIR.glob("*.toml"))
SMALL_CELLS = 100 * 100  # render only maps up to this size, to keep the suite quick


def test_there_are_scenarios():
    assert len(SCENARIO_FILES) >= 4


@pytest.mark.parametrize("path", SCENARIO_FILES, ids=lambda p: p.stem)
def test_scenario_smoke(path: Path, tmp_path: Path):
    sc = load_scenario(path)
    assert sc.name == path.stem
    assert path.read_text().startswith("#"), "each scenario opens with a comment header"
    occupancy = build_map(sc)
    assert occupancy.dtype == bool and occupancy.ndim == 2 and (~occupancy).any()
    ugvs, uav = start_positions(sc, occupancy)
    assert ugvs.shape == (sc.ugv.count, 2)
    assert not occupancy[ugvs[:, 0], ugvs[:, 1]].any()
    assert (uav is None) == (not sc.uav.enabled)
    if occupancy.size <= SMALL_CELLS:
        from deploy.output.render import render_scenario

        out = render_scenario(sc, tmp_path / f"{sc.name}.png")
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("path", SCENARIO_FILES, ids=lambda p: p.stem)
def test_scenario_map_is_reproducible(path: Path):
    sc = load_scenario(path)
    assert np.array_equal(build_map(sc), build_map(sc))


def test_render_state_draws_paths_and_uav(tmp_path: Path):
    from deploy.output.render import render_state

    occupancy = np.zeros((20, 30), dtype=bool)
    occupancy[5:9, 10:14] = True
    latency = np.linspace(0.0, 1.0, occupancy.size).reshape(occupancy.shape)
    paths = [np.array([[2, 3], [2, 4], [3, 4]]), np.array([[15, 25]])]
    fig = render_state(
        occupancy, latency, 1.0, np.array([[2, 3], [15, 25]]), 4.0,
        uav_position=(10, 20), fov=9, paths=paths, title="state",
    )  # fmt: skip
    ax = fig.axes[0]
    assert ax.get_xlim() == (0, 30) and ax.get_ylim() == (20, 0)  # row 0 at the top
    assert len(ax.lines) == 2  # one path (the one-cell path draws nothing) and the UAV marker
    fig.savefig(tmp_path / "state.png")
    assert (tmp_path / "state.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
