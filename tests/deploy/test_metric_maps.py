"""A robot's map_server map as a scenario: cropped, coarsened, ranges in metres, starts on free
cells, shipped to a host unchanged, and described in both units."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

from deploy.cli import main  # noqa: E402
from deploy.runtime.spec import build_spec, install_spec  # noqa: E402
from deploy.scenario.config import ScenarioError, load_scenario  # noqa: E402
from deploy.scenario.team import build_map, build_team  # noqa: E402

FREE, OCCUPIED, UNKNOWN = 254, 0, 205  # what map_saver writes

# The fine map's known room: rows 20..39, cols 30..59 at 0.05 m, walled, with a 2 x 2 pillar.
# Cropped with the default margin (one planning cell: 5 fine cells) to rows 15..44, cols 25..64,
# and coarsened to 0.25 m cells (5 x 5 fine cells each, blocked if any of them is):
EXPECTED = np.array(
    [
        [1, 1, 1, 1, 1, 1, 1, 1],  # fine rows 15..19: unknown
        [1, 1, 1, 1, 1, 1, 1, 1],  # 20..24: the top wall
        [1, 1, 0, 1, 1, 0, 1, 1],  # 25..29: the pillar in fine cols 44 and 45
        [1, 1, 0, 0, 0, 0, 1, 1],  # 30..34
        [1, 1, 1, 1, 1, 1, 1, 1],  # 35..39: the bottom wall
        [1, 1, 1, 1, 1, 1, 1, 1],  # 40..44: unknown
    ],
    dtype=bool,
)


def write_map_saver_map(folder: Path) -> Path:
    """A 60 x 80 map as ROS map_saver writes it: a P5 PGM with its comment line and a yaml."""
    image = np.full((60, 80), UNKNOWN, dtype=np.uint8)
    image[20:40, 30:60] = OCCUPIED
    image[21:39, 31:59] = FREE
    image[28:30, 44:46] = OCCUPIED
    header = b"P5\n# CREATOR: map_saver.cpp 0.050 m/pix\n80 60\n255\n"
    (folder / "world.pgm").write_bytes(header + image.tobytes())
    (folder / "world.yaml").write_text(
        "image: world.pgm\nresolution: 0.050000\norigin: [-10.000000, -10.000000, 0.000000]\n"
        "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n\n"
    )
    return folder / "world.yaml"


def scenario_file(folder: Path, body: str = "") -> Path:
    write_map_saver_map(folder)
    path = folder / "robot.toml"
    path.write_text(
        'name = "robot"\n[map]\nfile = "world.yaml"\ncell_m = 0.25\ncrop = "known"\n'
        "[ugv]\ncount = 2\nvis_range_m = 0.5\n[uav]\nfov_m = 1.0\ncomm_range_m = 2.5\n" + body
    )
    return path


def test_a_map_saver_map_is_cropped_and_coarsened_exactly(tmp_path):
    sc = load_scenario(scenario_file(tmp_path))
    np.testing.assert_array_equal(build_map(sc), EXPECTED)
    assert (sc.ugv.vis_range, sc.uav.fov, sc.uav.comm_range) == (2.0, 4, 10.0)


def test_crop_margin_and_no_coarsening(tmp_path):
    path = scenario_file(tmp_path)
    grid = build_map(load_scenario(path, ["map.cell_m=0.05", "map.crop_margin_m=0.1"]))
    assert grid.shape == (24, 34)  # fine rows 18..41, cols 28..61: the room and 2 cells a side
    assert grid[2:22, 2:32].sum() == 20 * 30 - (18 * 28 - 4)  # the walls and the pillar
    assert grid.sum() == grid.size - (18 * 28 - 4)  # the margin is unknown: blocked
    # At 0.25 m cells a 0.1 m margin is 2 fine cells too: 24 x 34 fine cells make 5 x 7.
    assert build_map(load_scenario(path, ["map.crop_margin_m=0.1"])).shape == (5, 7)


def test_starts_land_on_free_cells(tmp_path):
    for seed in range(8):
        team = build_team(load_scenario(scenario_file(tmp_path), [f"seed={seed}"]))
        assert not team.occupancy[team.ugv_starts[:, 0], team.ugv_starts[:, 1]].any()
        assert not team.occupancy[team.uav_start]  # a metric map: never over unknown space


def test_a_cell_that_is_not_a_multiple_of_the_resolution_is_refused(tmp_path):
    sc = load_scenario(scenario_file(tmp_path), ["map.cell_m=0.12"])
    with pytest.raises(ScenarioError) as info:
        build_map(sc)
    assert str(info.value) == (
        "robot.toml: map.cell_m: expected a whole multiple of the map's resolution (0.05 m), "
        "got 0.12 m (0.12 / 0.05 = 2.4)"
    )


def test_a_host_rebuilds_the_same_grid_and_ranges(tmp_path):
    sc = load_scenario(scenario_file(tmp_path))
    host = install_spec(build_spec(sc, "r1"), tmp_path / "host")
    assert host.map.file.endswith("map.npy") and host.map.cell_m == 0.25
    assert (host.ugv, host.uav) == (sc.ugv, sc.uav)
    a, b = build_team(sc), build_team(host)
    np.testing.assert_array_equal(a.occupancy, b.occupancy)
    np.testing.assert_array_equal(a.ugv_starts, b.ugv_starts)
    assert a.uav_start == b.uav_start


def test_check_shows_cells_and_metres(tmp_path, capsys):
    assert main(["check", str(scenario_file(tmp_path))]) == 0
    out = capsys.readouterr().out
    assert "6 x 8 cells (rows x cols) of 0.25 m = 1.5 x 2 m" in out
    assert "cropped to its known area + one cell" in out
    assert "vis_range 2 cells (0.5 m)" in out
    assert "fov 4 cells (1 m)  comm_range 10 cells (2.5 m)" in out
    assert "comm_range 5 cells (1.25 m)" in out  # the UGVs' default 5 cells
