"""Scenario schema: defaults, packaged files, every kind of error, overrides."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from deploy.scenario.config import (
    LatencyConfig,
    MapConfig,
    RadioConfig,
    Scenario,
    ScenarioError,
    UAVConfig,
    UGVConfig,
    load_scenario,
    resolve_path,
    scenario_from_dict,
    scenario_names,
    scenario_to_dict,
    with_changes,
)

MINIMAL = 'name = "x"\n'


def write(tmp_path: Path, text: str, name: str = "x.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def error_of(path: Path, overrides: tuple[str, ...] = ()) -> str:
    with pytest.raises(ScenarioError) as info:
        load_scenario(path, overrides)
    message = str(info.value)
    assert "\n" not in message
    return message


# --- defaults -------------------------------------------------------------------------------------


def test_defaults_match_design(tmp_path):
    sc = load_scenario(write(tmp_path, MINIMAL))
    assert (sc.name, sc.seed, sc.ticks) == ("x", 0, 500)
    assert sc.map == MapConfig(file=None, rows=50, cols=50, obstacles=10, obstacle_side=(4, 11))
    assert sc.latency == LatencyConfig(l_max=1.0, initial=None, rate=0.02)
    assert sc.latency.initial_latency == 1.0
    assert sc.ugv == UGVConfig(
        count=5, vis_range=5.0, comm_range=5.0, speed=1, planner="vpm", tp=10, tq=30,
        simulations=10, rrt_nodes=50, rrt_edge=4.0, particles=10, start="random",
    )  # fmt: skip
    assert sc.uav == UAVConfig(
        enabled=True, speed=6, fov=30, comm_range=15.0, policy="greedy", particles=10,
        weight_gain=1.0, heatmap_cell=10, checkpoint=None, start="random",
    )  # fmt: skip
    assert sc.radio == RadioConfig(model="disk", loss=0.0, max_message_bytes=262144)
    assert sc.source == (tmp_path / "x.toml").resolve()


def test_scenarios_are_frozen(tmp_path):
    sc = load_scenario(write(tmp_path, MINIMAL))
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.ugv.tq = 3  # type: ignore[misc]


def test_int_accepted_for_float(tmp_path):
    sc = load_scenario(write(tmp_path, MINIMAL + "[ugv]\nvis_range = 7\n"))
    assert sc.ugv.vis_range == 7.0 and isinstance(sc.ugv.vis_range, float)


# --- packaged scenarios ---------------------------------------------------------------------------


def test_packaged_names():
    assert {"paper-ugv", "paper-fig2", "paper-uav", "den312d"} <= set(scenario_names())


@pytest.mark.parametrize("name", scenario_names())
def test_packaged_scenario_loads_by_name(name):
    sc = load_scenario(name)
    assert sc.name == name
    assert sc.source is not None and sc.source.name == f"{name}.toml"


def test_paper_ugv_numbers():
    sc = load_scenario("paper-ugv")
    assert (sc.map.rows, sc.map.cols, sc.map.obstacles, sc.ugv.count) == (50, 50, 10, 5)
    assert (sc.ugv.vis_range, sc.ugv.comm_range, sc.ticks, sc.ugv.tp, sc.ugv.tq) == (
        5,
        5,
        500,
        10,
        30,
    )
    assert sc.ugv.planner == "vpm" and sc.uav.enabled


def test_paper_fig2_and_uav_numbers():
    fig2 = load_scenario("paper-fig2")
    assert (fig2.map.rows, fig2.map.cols, fig2.map.obstacles, fig2.ugv.count) == (120, 120, 60, 10)
    assert (fig2.ugv.vis_range, fig2.ugv.comm_range, fig2.ticks) == (15, 15, 500)
    uav = load_scenario("paper-uav")
    assert (uav.map.rows, uav.map.cols, uav.map.obstacles, uav.ugv.count) == (100, 100, 40, 4)
    assert (uav.ugv.planner, uav.ugv.speed, uav.ticks) == ("random", 3, 1000)
    assert (uav.uav.fov, uav.uav.speed, uav.uav.particles, uav.uav.policy) == (30, 6, 10, "greedy")


def test_unknown_name_lists_packaged():
    message = error_of(Path("no-such-scenario"))
    assert "no-such-scenario" in message and "paper-ugv" in message


def test_missing_file_is_named(tmp_path):
    assert "gone.toml" in error_of(tmp_path / "gone.toml")


# --- errors: each names the file and the key ------------------------------------------------------

ERRORS = [
    # (toml body after name, dotted key in the message, a fragment of what was expected)
    ("colour = 1\n", "colour: unknown key", "known: name, seed"),
    ("[ugv]\ncolour = 1\n", "ugv.colour: unknown key", "known: count, vis_range"),
    ("[nothing]\n", "nothing: unknown key", "known:"),
    ("[ugv]\ncount = 2.5\n", "ugv.count", "expected an integer >= 0, got 2.5"),
    ("[ugv]\ncount = true\n", "ugv.count", "expected an integer >= 0, got true"),
    ("seed = false\n", "seed", "expected an integer >= 0, got false"),
    ('[ugv]\nvis_range = "far"\n', "ugv.vis_range", 'expected a number > 0, got "far"'),
    ("[ugv]\nvis_range = true\n", "ugv.vis_range", "got true"),
    ("[ugv]\nvis_range = nan\n", "ugv.vis_range", "got nan"),
    ("ticks = 0\n", "ticks", "expected an integer >= 1, got 0"),
    ("seed = -1\n", "seed", "expected an integer >= 0, got -1"),
    ("[ugv]\ntp = 10\ntq = 5\n", "ugv.tq", "expected an integer >= tp (10), got 5"),
    ("[ugv]\ntq = 64\n", "ugv.tq", "expected an integer <= 63 (the planner's tick masks)"),
    ('[ugv]\nplanner = "best"\n', "ugv.planner", 'one of "vpm", "vpm-t"'),
    ('[uav]\npolicy = "smart"\n', "uav.policy", 'one of "random", "lawnmower"'),
    ('[radio]\nmodel = "mesh"\n', "radio.model", 'one of "disk", "los", "log_distance"'),
    ("[radio]\nloss = 1.0\n", "radio.loss", "expected a number in [0, 1), got 1.0"),
    ("[radio]\nmax_message_bytes = 100\n", "radio.max_message_bytes", "integer >= 1024"),
    ("[latency]\nl_max = 0\n", "latency.l_max", "expected a number > 0"),
    ("[latency]\ninitial = 2.0\n", "latency.initial", "[0, l_max (1)]"),
    ("[latency]\nrate = -0.1\n", "latency.rate", ">= 0"),
    ("[map]\nrows = 1\n", "map.rows", "integer >= 2"),
    ("[map]\nobstacle_side = [5, 4]\n", "map.obstacle_side", "1 <= lo <= hi"),
    ("[map]\nobstacle_side = [0, 4]\n", "map.obstacle_side", "1 <= lo <= hi"),
    ('[map]\nfile = "m.map"\nrows = 20\n', "map.rows", "not allowed together with map.file"),
    ('[map]\nfile = "m.map"\nobstacle_side = [1, 2]\n', "map.obstacle_side", "not allowed"),
    ("[uav]\nenabled = 1\n", "uav.enabled", "expected true or false, got 1"),
    ("[uav]\nstart = [1]\n", "uav.start", '"random" or a [row, col] cell'),
    ("[ugv]\ncount = 2\nstart = [[1, 2]]\n", "ugv.start", "expected 2 cells"),
    ("[ugv]\nstart = [[1, -2]]\ncount = 1\n", "ugv.start", "list of [row, col] cells"),
    ('[ugv]\nstart = "everywhere"\n', "ugv.start", '"random"'),
    ("ugv = 3\n", "ugv", "expected a table, got 3"),
    # metric maps
    ('[map]\ncrop = "known"\n', "map.crop", "needs map.file"),
    ('[map]\ncrop = "all"\nfile = "m.map"\n', "map.crop", 'one of "known"'),
    ('[map]\nfile = "m.map"\ncrop_margin_m = 1\n', "map.crop_margin_m", "only allowed"),
    ("[map]\ncell_m = 0\n", "map.cell_m", "expected a number > 0"),
    ("[map]\ncell_m = 1\n[uav]\nfov_m = 0.4\n", "uav.fov_m", "at least half a cell"),
    ('[map]\nfile = "gone.yaml"\n', "map.file", "cannot read the map's resolution"),
    # the log-distance radio
    ("[radio]\nsigma_db = -1\n", "radio.sigma_db", "expected a number >= 0"),
    ("[radio]\nexponent = 0\n", "radio.exponent", "expected a number > 0"),
    ('[radio]\ntx_power_dbm = "high"\n', "radio.tx_power_dbm", "expected a finite number"),
    ("[radio]\nsensitivity_dbm = inf\n", "radio.sensitivity_dbm", "a finite number"),
    ("[radio]\nd0_m = 0\n", "radio.d0_m", "expected a number > 0"),
    ("[radio]\nwatts = 1\n", "radio.watts", "unknown key"),
    ("[map]\ncell_m = 1\n[radio]\ncell_m = 2\n", "radio.cell_m", "not allowed on a metric map"),
]


@pytest.mark.parametrize(("body", "key", "expected"), ERRORS)
def test_error_names_file_and_key(tmp_path, body, key, expected):
    message = error_of(write(tmp_path, MINIMAL + body))
    assert message.startswith(f"x.toml: {key}"), message
    assert expected in message, message


def test_bad_name(tmp_path):
    message = error_of(write(tmp_path, 'name = "a b/c"\n'))
    assert message.startswith("x.toml: name: expected a name"), message


def test_missing_name(tmp_path):
    assert error_of(write(tmp_path, "seed = 1\n")) == "x.toml: name: missing (this key is required)"


def test_invalid_toml_gives_the_line(tmp_path):
    message = error_of(write(tmp_path, MINIMAL + "seed = 1\nticks == 3\n"))
    assert message.startswith("x.toml: line 3: invalid TOML ("), message


def test_not_utf8(tmp_path):
    path = tmp_path / "x.toml"
    path.write_bytes(b'name = "\xff"\n')
    assert error_of(path).startswith("x.toml: invalid TOML")


# --- overrides ------------------------------------------------------------------------------------


def test_overrides_apply():
    sc = load_scenario(
        "paper-ugv",
        ["ugv.tq=20", "seed=3", "uav.enabled=false", "ugv.count=2", "ugv.start=[[1,2],[3,4]]",
         "ugv.planner=vpm-t", "radio.loss = 0.25"],
    )  # fmt: skip
    assert (sc.ugv.tq, sc.seed, sc.uav.enabled, sc.ugv.planner) == (20, 3, False, "vpm-t")
    assert sc.ugv.start == ((1, 2), (3, 4)) and sc.radio.loss == 0.25


def test_override_applies_before_validation(tmp_path):
    path = write(tmp_path, MINIMAL + "[ugv]\ntp = 10\ntq = 5\n")
    assert load_scenario(path, ["ugv.tq=10"]).ugv.tq == 10


@pytest.mark.parametrize(
    ("override", "fragment"),
    [
        ("ugv.tq=5", "x.toml: --set ugv.tq: expected an integer >= tp (10), got 5"),
        ("ugv.tq=abc", 'x.toml: --set ugv.tq: expected an integer >= 1, got "abc"'),
        ("ugv.colour=red", "x.toml: --set ugv.colour: unknown key"),
        ("bogus.key=1", "x.toml: --set bogus: unknown key"),
        ("name.x=1", "x.toml: --set name.x: name is not a table"),
        ("seed.x=1", "x.toml: --set seed: expected an integer >= 0, got a table"),
        ("ugv.tq", "x.toml: --set ugv.tq: expected KEY=VALUE"),
        ("=3", "x.toml: --set =3: expected KEY=VALUE"),
        ("ugv..tq=3", "expected KEY=VALUE"),
        ("map.rows=30", None),
    ],
)
def test_bad_override(tmp_path, override, fragment):
    path = write(tmp_path, MINIMAL)
    if fragment is None:
        assert load_scenario(path, [override]).map.rows == 30
        return
    assert fragment in error_of(path, (override,))


def test_set_map_file_replaces_random_map(tmp_path):
    sc = load_scenario("paper-ugv", [f"map.file={tmp_path / 'm.npy'}"])
    assert sc.map.file == str(tmp_path / "m.npy")
    assert scenario_to_dict(sc)["map"] == {
        "file": str(tmp_path / "m.npy"), "cell_m": None, "crop": None, "crop_margin_m": None,
    }  # fmt: skip


def test_set_path_is_relative_to_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sc = load_scenario("paper-ugv", ["uav.checkpoint=policy.pt"])
    assert resolve_path(sc, sc.uav.checkpoint) == tmp_path / "policy.pt"


def test_set_map_rows_on_a_file_map_is_an_error():
    assert "--set map.rows: not allowed together with map.file" in error_of(
        Path("den312d"), ("map.rows=20",)
    )


def test_with_changes_validates():
    sc = load_scenario("paper-ugv")
    changed = with_changes(sc, {"ugv.tq": 20, "seed": 4})
    assert (changed.ugv.tq, changed.seed, changed.source) == (20, 4, sc.source)
    with pytest.raises(ScenarioError, match=r"paper-ugv.toml: --set ugv.tq: .*>= tp"):
        with_changes(sc, {"ugv.tq": 2})


@pytest.mark.parametrize("name", scenario_names())
def test_dict_round_trip(name):
    sc = load_scenario(name)
    data = scenario_to_dict(sc)
    assert "source" not in data
    assert scenario_from_dict(data, sc.source) == sc


def test_scenario_built_in_code_has_defaults():
    sc = Scenario(name="code")
    assert sc.ugv.tq == 30 and sc.source is None
    assert scenario_from_dict(scenario_to_dict(sc)) == sc


# --- metric maps: ranges in metres ----------------------------------------------------------------

ROS_YAML = (
    "image: m.pgm\nresolution: 0.05\norigin: [-10.0, -10.0, 0.0]\nnegate: 0\n"
    "occupied_thresh: 0.65\nfree_thresh: 0.196\n"
)


def metric(tmp_path: Path, body: str, overrides: tuple[str, ...] = ()):
    """A scenario on a ROS map yaml (the image is not read when the scenario loads)."""
    (tmp_path / "m.yaml").write_text(ROS_YAML)
    return load_scenario(write(tmp_path, MINIMAL + '[map]\nfile = "m.yaml"\n' + body), overrides)


def test_metres_become_cells_exactly(tmp_path):
    sc = metric(
        tmp_path,
        "cell_m = 0.25\n[ugv]\nvis_range_m = 2.0\ncomm_range_m = 0.75\n"
        "[uav]\nfov_m = 3.1\ncomm_range_m = 15\n",
    )
    assert (sc.ugv.vis_range, sc.ugv.comm_range) == (8.0, 3.0)
    assert (sc.uav.fov, sc.uav.comm_range) == (12, 60.0)  # 12.4 cells: the nearest whole cell
    assert (sc.ugv.vis_range_m, sc.uav.fov_m) == (2.0, 3.1)
    # 0.3 / 0.1 is 2.9999999999999996 in floats; the range is 3 cells, so offset (3, 0) is in.
    assert metric(tmp_path, "cell_m = 0.1\n[ugv]\nvis_range_m = 0.3\n").ugv.vis_range == 3.0


def test_a_ros_map_without_cell_m_takes_its_resolution(tmp_path):
    sc = metric(tmp_path, "[ugv]\nvis_range_m = 0.25\n")
    assert sc.map.cell_m == 0.05 and sc.ugv.vis_range == 5.0
    assert metric(tmp_path, "").map.cell_m == 0.05


def test_metric_scenario_round_trips(tmp_path):
    sc = metric(tmp_path, 'crop = "known"\n[ugv]\nvis_range_m = 2.0\n[uav]\nfov_m = 3\n')
    data = scenario_to_dict(sc)
    assert "vis_range" not in data["ugv"] and data["ugv"]["vis_range_m"] == 2.0
    assert data["map"]["cell_m"] == 0.05
    assert scenario_from_dict(data, sc.source) == sc


def test_cells_and_metres_together_are_refused(tmp_path):
    with pytest.raises(ScenarioError) as info:
        metric(tmp_path, "[ugv]\nvis_range = 5\nvis_range_m = 2.0\n")
    message = str(info.value)
    assert message == (
        "x.toml: ugv.vis_range_m: not allowed together with ugv.vis_range "
        "(cells or metres, not both)"
    )
    with pytest.raises(ScenarioError, match=r"^x.toml: --set uav.comm_range_m: not allowed"):
        metric(tmp_path, "[uav]\ncomm_range = 10\n", ("uav.comm_range_m=3",))


@pytest.mark.parametrize(
    "body",
    [
        "[ugv]\nvis_range_m = 2.0\n",  # a random map
        '[map]\nfile = "den.map"\n[uav]\nfov_m = 3.0\n',  # Moving AI
        '[map]\nfile = "m.npy"\ncrop = "known"\ncrop_margin_m = 1.0\n',
    ],
)
def test_metres_on_a_map_without_a_scale_are_refused(tmp_path, body):
    message = error_of(write(tmp_path, MINIMAL + body))
    assert (
        message.startswith("x.toml: ") and "metres need a map that knows its cell size" in message
    )


def test_cell_m_gives_a_map_without_a_scale_its_size(tmp_path):
    sc = load_scenario(write(tmp_path, MINIMAL + "[map]\ncell_m = 0.5\n[ugv]\ncomm_range_m = 4\n"))
    assert sc.ugv.comm_range == 8.0


# --- the log-distance radio -----------------------------------------------------------------------


def test_log_distance_keys_reach_the_radio(tmp_path):
    from comms.radio import LogDistance
    from deploy.scenario.team import radio_params

    sc = load_scenario(write(tmp_path, MINIMAL + '[radio]\nmodel = "log_distance"\n'))
    assert radio_params(sc).log_distance == LogDistance()  # the documented defaults, 1 m a cell
    assert not radio_params(sc).line_of_sight
    body = (
        '[radio]\nmodel = "log_distance_los"\ntx_power_dbm = 20\nl0_db = 35.5\nd0_m = 2\n'
        "exponent = 3\nexponent_blocked = 5\nsigma_db = 0\nsensitivity_dbm = -80\ncell_m = 0.5\n"
    )
    ld = radio_params(load_scenario(write(tmp_path, MINIMAL + body))).log_distance
    assert ld == LogDistance(20.0, 35.5, 2.0, 3.0, 0.0, -80.0, 0.5, blocked_exponent=5.0)
    assert radio_params(load_scenario("paper-ugv")).log_distance is None
    # On a metric map the radio measures in the map's cells.
    on_map = metric(tmp_path, 'cell_m = 0.25\n[radio]\nmodel = "log_distance"\n')
    assert radio_params(on_map).log_distance.cell_m == 0.25
