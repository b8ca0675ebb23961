"""Scenarios: the strict TOML schema of one experiment setup, loaded into frozen dataclasses."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import re
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.params import BASELINES, MAX_TQ, POLICIES, PlannerParams, UGVParams
from agents.params import PLANNERS as VPM_PLANNERS
from comms.messages import DEFAULT_MAX_BYTES
from world.maps import MapError, is_ros_map, ros_resolution

SCENARIO_DIR = Path(__file__).parent.parent / "scenarios"
UGV_PLANNERS = VPM_PLANNERS + BASELINES
RADIO_MODELS = ("disk", "los", "log_distance", "log_distance_los")
LOG_DISTANCE_MODELS = ("log_distance", "log_distance_los")
CROP_MODES = ("known",)
# Ranges that may be given in metres instead of cells: (section, cells key, metres key).
METRE_KEYS = (
    ("ugv", "vis_range", "vis_range_m"),
    ("ugv", "comm_range", "comm_range_m"),
    ("uav", "fov", "fov_m"),
    ("uav", "comm_range", "comm_range_m"),
)
# Keys holding a path: relative to the scenario file's folder, or to the working directory for --set.
_PATH_KEYS = frozenset({"map.file", "uav.checkpoint"})
_RANDOM_MAP_KEYS = ("rows", "cols", "obstacles", "obstacle_side")
# Names end up in run ids and Zenoh keys, so they keep to characters safe in both.
_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")

Check = Callable[[Any], Any]


class ScenarioError(ValueError):
    """A scenario cannot be used; the one-line message names the file, the key and what was wrong."""


class _Bad(Exception):
    """A value failed a check; `key` is relative to the table being checked ("" for the value)."""

    def __init__(self, detail: str, key: str = "") -> None:
        super().__init__(detail)
        self.detail = detail
        self.key = key


# --- Checkers: each takes the raw TOML value and returns the typed one, or raises _Bad. ---------


def _show(value: Any) -> str:
    """A value the way TOML writes it, kept short for a one-line message."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, str):
        text = json.dumps(value)
    elif isinstance(value, dict):
        text = "a table"
    elif isinstance(value, list | tuple):
        text = "[" + ", ".join(_show(v) for v in value) + "]"
    else:
        text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _expected(what: str, value: Any) -> _Bad:
    return _Bad(f"expected {what}, got {_show(value)}")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _integer(lo: int) -> Check:
    def check(value: Any) -> int:
        if not _is_int(value) or value < lo:
            raise _expected(f"an integer >= {lo}", value)
        return value

    return check


def _number(lo: float, *, lo_open: bool = False, hi: float | None = None) -> Check:
    """A finite float (an int is accepted) with lo < x or lo <= x, and x < hi when hi is given."""
    bound = f"> {lo:g}" if lo_open else f">= {lo:g}"
    what = f"a number in [{lo:g}, {hi:g})" if hi is not None else f"a number {bound}"

    def check(value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _expected(what, value)
        x = float(value)
        if not math.isfinite(x) or x < lo or (lo_open and x == lo) or (hi is not None and x >= hi):
            raise _expected(what, value)
        return x

    return check


def _finite(value: Any) -> float:
    """Any finite number (a power in dBm may be negative)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise _expected("a finite number", value)
    return float(value)


def _optional(check: Check) -> Check:
    """None passes (only a dict from scenario_to_dict holds it; TOML has no null)."""
    return lambda value: None if value is None else check(value)


def _boolean(value: Any) -> bool:
    if not isinstance(value, bool):
        raise _expected("true or false", value)
    return value


def _one_of(options: Sequence[str]) -> Check:
    what = "one of " + ", ".join(json.dumps(o) for o in options)

    def check(value: Any) -> str:
        if not isinstance(value, str) or value not in options:
            raise _expected(what, value)
        return value

    return check


# A plug-in planner: "package.module:factory" (deploy/scenario/plugins.py).
PLUGIN_SPEC = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*$")


def _planner(value: Any) -> str:
    if isinstance(value, str) and (value in UGV_PLANNERS or PLUGIN_SPEC.match(value)):
        return value
    raise _expected(
        "one of " + ", ".join(json.dumps(o) for o in UGV_PLANNERS) + ' or "module:factory"', value
    )


def _path(value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise _expected("a non-empty path string", value)
    return value


def _name(value: Any) -> str:
    if not isinstance(value, str) or not _NAME_RE.fullmatch(value):
        raise _expected("a name of letters, digits, '.', '_' and '-'", value)
    return value


def _side_range(value: Any) -> tuple[int, int]:
    ok = isinstance(value, list | tuple) and len(value) == 2 and all(_is_int(v) for v in value)
    if not ok or not 1 <= value[0] <= value[1]:
        raise _expected("[lo, hi] integers with 1 <= lo <= hi", value)
    return int(value[0]), int(value[1])


def _is_cell(value: Any) -> bool:
    return (
        isinstance(value, list | tuple)
        and len(value) == 2
        and all(_is_int(v) and v >= 0 for v in value)
    )


def _ugv_start(value: Any) -> str | tuple[tuple[int, int], ...]:
    if value == "random":
        return value
    if not isinstance(value, list | tuple) or not all(_is_cell(v) for v in value):
        raise _expected('"random" or a list of [row, col] cells', value)
    return tuple((int(r), int(c)) for r, c in value)


def _uav_start(value: Any) -> str | tuple[int, int]:
    if value == "random":
        return value
    if not _is_cell(value):
        raise _expected('"random" or a [row, col] cell', value)
    return int(value[0]), int(value[1])


def _key(default: Any, check: Check) -> Any:
    """A TOML key: its default and the check its value must pass."""
    return field(default=default, metadata={"check": check})


def _section(cls: type) -> Any:
    """A TOML table parsed into `cls`; a missing table means all defaults."""
    return field(default_factory=cls, metadata={"section": cls})


# --- The schema (defaults are the paper's; see docs/scenarios.md) -------------------------------


@dataclass(frozen=True)
class MapConfig:
    """[map]: a map file, or a seeded random map of non-overlapping rectangles."""

    file: str | None = _key(None, _optional(_path))  # relative to the scenario file's folder
    rows: int = _key(50, _integer(2))
    cols: int = _key(50, _integer(2))
    obstacles: int = _key(10, _integer(0))
    obstacle_side: tuple[int, int] = _key((4, 11), _side_range)  # closed range of rectangle sides
    # Metres per planning cell: a ROS map's resolution coarsened to it (set to the resolution when
    # the scenario loads, if not given); on a map without a scale, the size of one of its cells.
    cell_m: float | None = _key(None, _optional(_number(0.0, lo_open=True)))
    crop: str | None = _key(None, _optional(_one_of(CROP_MODES)))  # "known": to the known area
    crop_margin_m: float | None = _key(None, _optional(_number(0.0)))  # None: one planning cell


@dataclass(frozen=True)
class LatencyConfig:
    """[latency]: every free cell's latency lives in [0, l_max] and grows by `rate` a tick unseen."""

    l_max: float = _key(1.0, _number(0.0, lo_open=True))
    initial: float | None = _key(None, _optional(_number(0.0)))  # None: start at l_max
    rate: float = _key(0.02, _number(0.0))

    @property
    def initial_latency(self) -> float:
        return self.l_max if self.initial is None else self.initial


@dataclass(frozen=True)
class UGVConfig:
    """[ugv]: the ground team and its planner (Algorithm 1)."""

    count: int = _key(5, _integer(0))
    vis_range: float = _key(5.0, _number(0.0, lo_open=True))  # cells
    comm_range: float = _key(5.0, _number(0.0))  # cells
    # The same in metres, on a metric map (instead of the cells key; it then sets that key).
    vis_range_m: float | None = _key(None, _optional(_number(0.0, lo_open=True)))
    comm_range_m: float | None = _key(None, _optional(_number(0.0)))
    speed: int = _key(UGVParams.speed, _integer(1))  # unit moves per tick
    planner: str = _key(UGVParams.planner, _planner)  # or a plug-in, "package.module:factory"
    tp: int = _key(PlannerParams.tp, _integer(1))  # ticks executed per planning round
    tq: int = _key(PlannerParams.tq, _integer(1))  # planned path length (extended horizon), >= tp
    simulations: int = _key(PlannerParams.simulations, _integer(1))
    rrt_nodes: int = _key(PlannerParams.rrt_nodes, _integer(1))
    # RRT max edge length in cells
    rrt_edge: float = _key(PlannerParams.rrt_edge, _number(0.0, lo_open=True))
    particles: int = _key(UGVParams.particles, _integer(1))  # per other UGV
    # Beyond the paper: beacons carry the sender's planned cell at the next round start and the
    # freshest position it knows of every teammate, relayed from robot to robot.
    gossip: bool = _key(UGVParams.gossip, _boolean)
    # Beyond the paper: every RRT also offers a greedy rollout (agents/ugv/rrt.py greedy_chain);
    # false is the paper's candidate set exactly.
    rollout: bool = _key(PlannerParams.rollout, _boolean)
    # Beyond the paper: a simulated teammate sampled too far to see anything this robot could
    # see within the horizon is not simulated (agents/ugv/planner.py reach_limits).
    prune: bool = _key(PlannerParams.prune, _boolean)
    start: str | tuple[tuple[int, int], ...] = _key("random", _ugv_start)


@dataclass(frozen=True)
class UAVConfig:
    """[uav]: the aerial robot, its L-PF (Algorithm 2) and its policy."""

    enabled: bool = _key(True, _boolean)
    speed: int = _key(6, _integer(1))  # cells per tick
    fov: int = _key(30, _integer(1))  # side of the square field of view, in cells
    comm_range: float = _key(15.0, _number(0.0))  # cells
    # The same in metres, on a metric map (instead of the cells key; it then sets that key).
    fov_m: float | None = _key(None, _optional(_number(0.0, lo_open=True)))
    comm_range_m: float | None = _key(None, _optional(_number(0.0)))
    policy: str = _key("greedy", _one_of(POLICIES))
    particles: int = _key(10, _integer(1))  # per UGV
    weight_gain: float = _key(1.0, _number(0.0))  # the paper's D
    heatmap_cell: int = _key(10, _integer(1))  # side of a coarse heatmap cell, in cells
    checkpoint: str | None = _key(None, _optional(_path))  # PPO policy, relative to the file
    start: str | tuple[int, int] = _key("random", _uav_start)


@dataclass(frozen=True)
class RadioConfig:
    """[radio]: the link model between robots."""

    model: str = _key("disk", _one_of(RADIO_MODELS))
    loss: float = _key(0.0, _number(0.0, hi=1.0))
    max_message_bytes: int = _key(DEFAULT_MAX_BYTES, _integer(1024))
    # The log-distance models (docs/radio.md); defaults are gz-sim RFComms' range model.
    tx_power_dbm: float = _key(27.0, _finite)
    l0_db: float = _key(40.0, _finite)  # path loss at d0_m
    d0_m: float = _key(1.0, _number(0.0, lo_open=True))
    exponent: float = _key(2.5, _number(0.0, lo_open=True))
    exponent_blocked: float = _key(4.0, _number(0.0, lo_open=True))  # log_distance_los only
    sigma_db: float = _key(10.0, _number(0.0))
    sensitivity_dbm: float = _key(-90.0, _finite)
    # Metres per cell for a map that has no scale; a metric map's own map.cell_m is used instead.
    cell_m: float | None = _key(None, _optional(_number(0.0, lo_open=True)))  # None: 1 m


@dataclass(frozen=True)
class RecordConfig:
    """[record]: what the recording shows (not what the run does)."""

    trail_ticks: int = _key(50, _integer(0))  # cells of each robot's trail; 0: no trails


@dataclass(frozen=True)
class Scenario:
    """One experiment setup: a map, a team, their planners and the radio, for `ticks` ticks."""

    name: str = field(metadata={"check": _name})
    seed: int = _key(0, _integer(0))
    ticks: int = _key(500, _integer(1))
    map: MapConfig = _section(MapConfig)
    latency: LatencyConfig = _section(LatencyConfig)
    ugv: UGVConfig = _section(UGVConfig)
    uav: UAVConfig = _section(UAVConfig)
    radio: RadioConfig = _section(RadioConfig)
    record: RecordConfig = _section(RecordConfig)
    source: Path | None = None  # the file it came from; not a TOML key


# --- Checks that involve several keys of one table ------------------------------------------------


def _check_map(m: MapConfig, table: Mapping[str, Any]) -> None:
    if m.file is not None:
        for key in _RANDOM_MAP_KEYS:
            if key in table:
                raise _Bad("not allowed together with map.file", key)
    elif m.crop is not None:
        raise _Bad("needs map.file (a random map has no unknown cells to crop)", "crop")
    if m.crop_margin_m is not None and m.crop is None:
        raise _Bad("only allowed together with map.crop", "crop_margin_m")


def _check_latency(lat: LatencyConfig, table: Mapping[str, Any]) -> None:
    if lat.initial is not None and lat.initial > lat.l_max:
        what = f"a number in [0, l_max ({lat.l_max:g})]"
        raise _Bad(f"expected {what}, got {_show(table['initial'])}", "initial")


def _check_ugv(ugv: UGVConfig, table: Mapping[str, Any]) -> None:
    if ugv.tq < ugv.tp:
        raise _Bad(f"expected an integer >= tp ({ugv.tp}), got {ugv.tq}", "tq")
    if ugv.tq > MAX_TQ:
        raise _Bad(
            f"expected an integer <= {MAX_TQ} (the planner's tick masks), got {ugv.tq}", "tq"
        )
    if ugv.start != "random" and len(ugv.start) != ugv.count:
        detail = f"expected {ugv.count} cells (one per UGV, ugv.count), got {len(ugv.start)}"
        raise _Bad(detail, "start")


_METRE_FIELDS = tuple(
    ({"ugv": UGVConfig, "uav": UAVConfig}[section], cells, metres)
    for section, cells, metres in METRE_KEYS
)

_CROSS_CHECKS: dict[type, Callable[[Any, Mapping[str, Any]], None]] = {
    MapConfig: _check_map,
    LatencyConfig: _check_latency,
    UGVConfig: _check_ugv,
}


# --- Parsing --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Context:
    """Where values come from, for error messages: the file's label and the keys set by --set."""

    label: str
    overridden: frozenset[str] = frozenset()

    def error(self, dotted: str, detail: str) -> ScenarioError:
        from_set = any(
            dotted == k or k.startswith(dotted + ".") or dotted.startswith(k + ".")
            for k in self.overridden
        )
        return ScenarioError(f"{self.label}: {'--set ' if from_set else ''}{dotted}: {detail}")


def _parse_table(cls: type, table: Any, prefix: str, ctx: _Context) -> Any:
    """Check one TOML table against the dataclass `cls` and build it."""
    if not isinstance(table, dict):
        raise ctx.error(prefix.rstrip(".") or "(top level)", _expected("a table", table).detail)
    specs = {f.name: f for f in dataclasses.fields(cls) if f.metadata}
    for key in table:
        if key not in specs:
            raise ctx.error(prefix + key, f"unknown key (known: {', '.join(specs)})")
    values = {}
    for name, spec in specs.items():
        dotted = prefix + name
        if "section" in spec.metadata:
            values[name] = _parse_table(
                spec.metadata["section"], table.get(name, {}), dotted + ".", ctx
            )
        elif name in table:
            try:
                values[name] = spec.metadata["check"](table[name])
            except _Bad as bad:
                raise ctx.error(dotted, bad.detail) from None
        elif spec.default is dataclasses.MISSING:
            raise ctx.error(dotted, "missing (this key is required)")
    built = cls(**values)
    if cls in _CROSS_CHECKS:
        try:
            _CROSS_CHECKS[cls](built, table)
        except _Bad as bad:
            raise ctx.error(prefix + bad.key, bad.detail) from None
    return built


def _parse(data: Any, ctx: _Context, source: Path | None) -> Scenario:
    sc = dataclasses.replace(_parse_table(Scenario, data, "", ctx), source=source)
    return _resolve_metres(sc, data, ctx)


# Metres become cells rounded to this many decimals, so that 0.3 m at 0.1 m a cell is 3 cells
# (not 2.9999999999999996, which would leave out the cell at exactly 3).
_CELL_DECIMALS = 9


def metres_to_cells(metres: float, cell_m: float) -> float:
    """A length in metres as planning cells of `cell_m` metres (rounded to 1e-9 cells)."""
    return round(metres / cell_m, _CELL_DECIMALS)


def _resolve_metres(sc: Scenario, data: Mapping[str, Any], ctx: _Context) -> Scenario:
    """Set map.cell_m of a ROS map from its yaml when not given, and every range given in metres
    as the cells key it stands for. A ROS map's yaml is read here, when the scenario loads."""
    m = sc.map
    if m.file is not None and m.cell_m is None and is_ros_map(m.file):
        try:
            resolution = ros_resolution(resolve_path(sc, m.file))
        except MapError as e:
            raise ctx.error("map.file", f"cannot read the map's resolution: {e}") from None
        sc = dataclasses.replace(sc, map=dataclasses.replace(m, cell_m=resolution))
    cell_m = sc.map.cell_m
    if sc.radio.cell_m is not None and cell_m is not None:
        raise ctx.error(
            "radio.cell_m",
            f"not allowed on a metric map (the radio uses map.cell_m, {cell_m:g} m)",
        )
    if m.crop_margin_m is not None and cell_m is None:  # a Moving AI or .npy map, say
        raise ctx.error("map.crop_margin_m", _NOT_METRIC)
    for section, cells_key, metres_key in METRE_KEYS:
        table = data.get(section, {})
        metres = getattr(getattr(sc, section), metres_key)
        if metres is None:
            continue
        dotted = f"{section}.{metres_key}"
        if cells_key in table:
            raise ctx.error(
                dotted,
                f"not allowed together with {section}.{cells_key} (cells or metres, not both)",
            )
        if cell_m is None:
            raise ctx.error(dotted, _NOT_METRIC)
        cells = metres_to_cells(metres, cell_m)
        if cells_key == "fov":  # a whole number of cells, the nearest
            cells = math.floor(cells + 0.5)
            if cells < 1:
                raise ctx.error(
                    dotted, f"expected at least half a cell ({cell_m / 2:g} m), got {metres:g}"
                )
        part = dataclasses.replace(getattr(sc, section), **{cells_key: cells})
        sc = dataclasses.replace(sc, **{section: part})
    return sc


_NOT_METRIC = (
    "metres need a map that knows its cell size: a ROS .yaml map.file, or map.cell_m "
    "(a Moving AI, .npy or random map has no scale)"
)


def _parse_value(text: str) -> Any:
    """A --set value read as TOML (20, 0.5, true, [[1, 2]], "x"), else taken as a plain string."""
    try:
        parsed = tomllib.loads(f"v = {text}")
    except tomllib.TOMLDecodeError:
        return text
    return parsed["v"] if list(parsed) == ["v"] else text


def _set_dotted(data: dict, key: str, value: Any, label: str) -> None:
    parts = key.split(".")
    node = data
    for i, part in enumerate(parts[:-1]):
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ScenarioError(f"{label}: --set {key}: {'.'.join(parts[: i + 1])} is not a table")
    node[parts[-1]] = value


def _apply_overrides(
    data: dict, overrides: Sequence[str], label: str
) -> tuple[dict, frozenset[str]]:
    """Apply `key=value` strings to a copy of the TOML data; returns it and the keys they set."""
    data = copy.deepcopy(data)
    keys = set()
    for text in overrides:
        key, sep, raw = text.partition("=")
        key = key.strip()
        if not sep or not all(key.split(".")):
            raise ScenarioError(f"{label}: --set {text}: expected KEY=VALUE, e.g. ugv.tq=20")
        value = _parse_value(raw.strip())
        if key in _PATH_KEYS and isinstance(value, str) and value:
            value = os.path.abspath(value)  # a path typed on the command line is from here
        _set_dotted(data, key, value, label)
        keys.add(key)
    if "map.file" in keys:  # a map file set from the command line replaces the file's random map
        for name in _RANDOM_MAP_KEYS:
            if f"map.{name}" not in keys:
                data["map"].pop(name, None)
    return data, frozenset(keys)


def _read_toml(path: Path, label: str) -> dict:
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise ScenarioError(f"{label}: cannot read the scenario file ({e.strerror})") from None
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ScenarioError(f"{label}: invalid TOML (not UTF-8 text)") from None
    except tomllib.TOMLDecodeError as e:
        match = re.fullmatch(r"(.*) \(at line (\d+), column (\d+)\)", str(e))
        if match is None:
            raise ScenarioError(f"{label}: invalid TOML ({e})") from None
        what, line, column = match.groups()
        raise ScenarioError(
            f"{label}: line {line}: invalid TOML ({what}, column {column})"
        ) from None


def _find(path_or_name: str | Path) -> Path:
    """A scenario file: a path as given, or a bare name of a packaged scenario."""
    text = str(path_or_name)
    path = Path(text)
    bare = "/" not in text and os.sep not in text and not text.endswith(".toml")
    if not bare or path.is_file():
        return path
    packaged = SCENARIO_DIR / f"{text}.toml"
    if not packaged.is_file():
        known = ", ".join(scenario_names())
        raise ScenarioError(
            f"{text}: no such scenario file or packaged scenario (packaged: {known})"
        )
    return packaged


# --- Public API -----------------------------------------------------------------------------------


def scenario_names() -> list[str]:
    """Names of the packaged scenarios (deploy/scenarios/*.toml), sorted."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_scenario(path_or_name: str | Path, overrides: Sequence[str] = ()) -> Scenario:
    """Load and validate a scenario file (or a packaged one by name), applying `--set` overrides.

    `overrides` are "dotted.key=value" strings with the value read as TOML (a plain string when it
    does not parse); they apply before validation. Every problem raises ScenarioError.
    """
    path = _find(path_or_name)
    label = path.name
    data, overridden = _apply_overrides(_read_toml(path, label), overrides, label)
    return _parse(data, _Context(label, overridden), path.resolve())


def scenario_from_dict(data: Mapping[str, Any], source: Path | None = None) -> Scenario:
    """Validate a scenario given as a dict (as TOML would load it, or from scenario_to_dict)."""
    label = source.name if source is not None else f"scenario {data.get('name', '?')}"
    return _parse(dict(data), _Context(label), source)


def with_changes(sc: Scenario, changes: Mapping[str, Any]) -> Scenario:
    """A validated copy of `sc` with dotted keys changed, e.g. {"ugv.tq": 20, "seed": 3}.

    A new map.file keeps the loaded map.cell_m; add {"map.cell_m": None} to take the new ROS
    map's own resolution."""
    label = scenario_label(sc)
    data = scenario_to_dict(sc)
    for key, value in changes.items():
        _set_dotted(data, key, value, label)
    return _parse(data, _Context(label, frozenset(changes)), sc.source)


def scenario_to_dict(sc: Scenario) -> dict[str, Any]:
    """The scenario as plain TOML-like data (lists, None for unset paths), without `source`.

    It parses back to an equal scenario with scenario_from_dict(d, sc.source).
    """
    return _table_to_dict(sc)


def _table_to_dict(obj: Any) -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if "section" in f.metadata:
            out[f.name] = _table_to_dict(value)
        elif "check" in f.metadata:
            out[f.name] = _plain(value)
    if isinstance(obj, MapConfig) and obj.file is not None:
        for key in _RANDOM_MAP_KEYS:
            del out[key]
    for section_cls, cells_key, metres_key in _METRE_FIELDS:
        if isinstance(obj, section_cls) and out[metres_key] is not None:
            del out[cells_key]  # it follows from the metres
    return out


def _plain(value: Any) -> Any:
    return [_plain(v) for v in value] if isinstance(value, tuple) else value


def resolve_path(sc: Scenario, path: str) -> Path:
    """A path from the scenario (map.file, uav.checkpoint) made usable: relative to its file's folder."""
    base = sc.source.parent if sc.source is not None else Path.cwd()
    return base / path


def scenario_label(sc: Scenario) -> str:
    """How messages name the scenario: its file's name, or `scenario NAME` for one built in code."""
    return sc.source.name if sc.source is not None else f"scenario {sc.name}"
