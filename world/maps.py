"""Occupancy grids (True = blocked, indexed [row, col]): seeded random rectangles and map files."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from PIL import Image


class MapError(ValueError):
    """A map cannot be made or read; the message names the file (if any) and what is wrong."""


def random_map(
    rows: int,
    cols: int,
    obstacles: int,
    obstacle_side: tuple[int, int],
    rng: np.random.Generator,
    max_tries: int = 100_000,
) -> np.ndarray:
    """Place `obstacles` non-overlapping axis-aligned rectangles with sides in `obstacle_side`.

    Each side is drawn uniformly from the closed range; a rectangle that would overlap one already
    placed (or leave the map) is redrawn. Rectangles may touch. Raises MapError if they do not fit
    within `max_tries` draws.
    """
    lo, hi = obstacle_side
    if not 1 <= lo <= hi:
        raise MapError(f"obstacle_side must satisfy 1 <= min <= max, got {obstacle_side}")
    if obstacles > 0 and lo > min(rows, cols):
        raise MapError(f"obstacles of side >= {lo} cannot fit in a {rows}x{cols} map")
    occupancy = np.zeros((rows, cols), dtype=bool)
    placed = 0
    for _ in range(max_tries):
        if placed == obstacles:
            break
        h, w = (int(x) for x in rng.integers(lo, hi + 1, size=2))
        if h > rows or w > cols:
            continue
        r = int(rng.integers(0, rows - h + 1))
        c = int(rng.integers(0, cols - w + 1))
        if occupancy[r : r + h, c : c + w].any():
            continue
        occupancy[r : r + h, c : c + w] = True
        placed += 1
    if placed < obstacles:
        raise MapError(
            f"only {placed} of {obstacles} obstacles of side {lo}..{hi} fit in a {rows}x{cols} map"
        )
    return occupancy


def random_free_cells(
    occupancy: np.ndarray, count: int, rng: np.random.Generator, distinct: bool = True
) -> np.ndarray:
    """(count, 2) int64 positions drawn uniformly from the free cells (distinct when possible)."""
    free = np.argwhere(~occupancy).astype(np.int64)
    if len(free) == 0:
        raise MapError("the map has no free cell")
    replace = not distinct or count > len(free)
    return free[rng.choice(len(free), size=count, replace=replace)]


_MOVINGAI_PASSABLE = frozenset(".GS")
_MOVINGAI_BLOCKED = frozenset("@OTW")
_ROS_REQUIRED = ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh")
_ROS_MODES = ("trinary", "scale", "raw")
_8BIT = ("1", "L", "LA", "P", "PA", "RGB", "RGBA")


@dataclass(frozen=True, eq=False)
class MapFile:
    """A map file as read: its grid, which of its cells the file knows, and its scale."""

    occupancy: np.ndarray  # (rows, cols) bool, True = blocked (unknown cells included)
    known: np.ndarray  # (rows, cols) bool, False where the file marks the cell unknown
    resolution: float | None  # metres per cell (a ROS yaml's `resolution`); None: no scale


def load_map(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an occupancy grid from a file, choosing the format by extension.

    `.map` is a Moving AI benchmark map, `.yaml`/`.yml` a ROS map_server description plus its image,
    `.npy` a NumPy array. Returns a C-contiguous bool array of shape (rows, cols), indexed
    [row, col], True = blocked. Every problem (unknown extension, missing or unreadable file, bad
    content, a map with no free cell) raises MapError whose message starts with `path`.
    """
    return read_map(path).occupancy


def read_map(path: str | os.PathLike[str]) -> MapFile:
    """load_map's grid, with the file's unknown cells and its resolution (see MapFile).

    Only a ROS map has unknown cells (trinary and raw modes) and a resolution; a Moving AI or
    `.npy` map is known everywhere and has no scale.
    """
    label = str(path)
    loaders = {".map": _load_movingai, ".yaml": _load_ros, ".yml": _load_ros, ".npy": _load_npy}
    suffix = Path(path).suffix.lower()
    if suffix not in loaders:
        raise MapError(f"{label}: unknown map extension {suffix!r} (expected .map, .yaml or .npy)")
    if not Path(path).is_file():
        raise MapError(f"{label}: no such file")
    loaded = loaders[suffix](Path(path), label)
    occupancy, known, resolution = loaded if isinstance(loaded, tuple) else (loaded, None, None)
    if occupancy.all():
        raise MapError(f"{label}: the map has no free cell")
    occupancy = np.ascontiguousarray(occupancy, dtype=bool)
    known = np.ones_like(occupancy) if known is None else np.ascontiguousarray(known, dtype=bool)
    return MapFile(occupancy, known, resolution)


def is_ros_map(path: str | os.PathLike[str]) -> bool:
    """Whether load_map reads `path` as a ROS map_server yaml (the one format with a scale)."""
    return Path(path).suffix.lower() in (".yaml", ".yml")


def ros_resolution(path: str | os.PathLike[str]) -> float:
    """A ROS map yaml's `resolution` in metres per cell, checked like load_map checks the whole
    yaml (the image is not read). Raises MapError naming `path`."""
    label = str(path)
    if not Path(path).is_file():
        raise MapError(f"{label}: no such file")
    doc = _ros_doc(Path(path), label)
    _ros_fields(doc, label)
    return float(doc["resolution"])


def known_box(known: np.ndarray, margin: int) -> tuple[slice, slice]:
    """Row and column slices of the bounding box of the known cells, grown by `margin` cells on
    every side and clipped to the grid. Raises MapError if no cell is known."""
    if margin < 0:
        raise MapError(f"a crop margin must be >= 0 cells, got {margin}")
    rows = np.flatnonzero(known.any(axis=1))
    cols = np.flatnonzero(known.any(axis=0))
    if len(rows) == 0:
        raise MapError("the map has no known cell to crop to")
    r0, r1 = max(int(rows[0]) - margin, 0), min(int(rows[-1]) + 1 + margin, known.shape[0])
    c0, c1 = max(int(cols[0]) - margin, 0), min(int(cols[-1]) + 1 + margin, known.shape[1])
    return slice(r0, r1), slice(c0, c1)


def coarsen(occupancy: np.ndarray, factor: int) -> np.ndarray:
    """Planning cells of `factor` x `factor` map cells: blocked if any map cell in it is.

    Cell (i, j) covers map rows factor*i .. factor*i + factor - 1 (and the same for columns). The
    grid is ceil(rows / factor) x ceil(cols / factor): a last cell that reaches past the map's edge
    is blocked, since what lies beyond the map is not known to be free.
    """
    if factor < 1:
        raise MapError(f"a coarsening factor must be >= 1, got {factor}")
    rows, cols = occupancy.shape
    out_r, out_c = -(-rows // factor), -(-cols // factor)
    padded = np.ones((out_r * factor, out_c * factor), dtype=bool)
    padded[:rows, :cols] = occupancy
    blocks = padded.reshape(out_r, factor, out_c, factor)
    return np.ascontiguousarray(blocks.any(axis=(1, 3)))


# A cell size within this relative distance of a whole multiple of the resolution is that
# multiple (0.15 / 0.05 is 2.9999999999999996 in floats).
_RATIO_TOLERANCE = 1e-6


def coarsen_factor(resolution: float, cell_m: float) -> int:
    """How many map cells of `resolution` metres make a planning cell of `cell_m` metres: a whole
    number >= 1, or MapError (a cell size that is not a whole multiple of the resolution)."""
    ratio = cell_m / resolution
    factor = round(ratio)
    if factor < 1 or abs(ratio - factor) > _RATIO_TOLERANCE * ratio:
        raise MapError(
            f"expected a whole multiple of the map's resolution ({resolution:g} m), got "
            f"{cell_m:g} m ({cell_m:g} / {resolution:g} = {ratio:.6g})"
        )
    return int(factor)


def _read_text(path: Path, label: str) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise MapError(f"{label}: cannot read the file as UTF-8 text: {e}") from e


def _load_movingai(path: Path, label: str) -> np.ndarray:
    """Moving AI `.map`: header `type octile`, `height H`, `width W`, `map` in this fixed order,
    then H rows of W symbols. `.`, `G` and `S` (swamp) are passable; `@`, `O`, `T` (trees) and `W`
    (water) are blocked. Trailing whitespace, CRLF line ends and empty lines after the last row are
    allowed; anything else (a missing or garbled header, a wrong row count or length, an unknown
    symbol) is an error. Rows and columns in messages count from 0 like the grid, lines from 1.
    """
    lines = [line.rstrip() for line in _read_text(path, label).split("\n")]
    while lines and not lines[-1]:
        lines.pop()
    if len(lines) < 4:
        raise MapError(f"{label}: header is incomplete, expected 'type', 'height', 'width', 'map'")
    if lines[0].split() != ["type", "octile"]:
        raise MapError(f"{label}: line 1 must be 'type octile', got {lines[0]!r}")
    height = _movingai_size(lines[1], "height", 2, label)
    width = _movingai_size(lines[2], "width", 3, label)
    if lines[3] != "map":
        raise MapError(f"{label}: line 4 must be 'map', got {lines[3]!r}")
    rows = lines[4:]
    if len(rows) != height:
        raise MapError(f"{label}: has {len(rows)} rows, expected height {height}")
    known = _MOVINGAI_PASSABLE | _MOVINGAI_BLOCKED
    for r, row in enumerate(rows):
        if len(row) != width:
            raise MapError(
                f"{label}: row {r} (line {r + 5}) has {len(row)} cells, expected {width}"
            )
        for c, symbol in enumerate(row):
            if symbol not in known:
                raise MapError(
                    f"{label}: unknown symbol {symbol!r} at row {r}, column {c} (line {r + 5})"
                )
    return np.array([[symbol in _MOVINGAI_BLOCKED for symbol in row] for row in rows], dtype=bool)


def _movingai_size(line: str, key: str, lineno: int, label: str) -> int:
    fields = line.split()
    if len(fields) != 2 or fields[0] != key:
        raise MapError(f"{label}: line {lineno} must be '{key} <int>', got {line!r}")
    if not fields[1].isdecimal() or int(fields[1]) <= 0:
        raise MapError(f"{label}: {key} must be a positive integer, got {fields[1]!r}")
    return int(fields[1])


def _load_ros(path: Path, label: str) -> tuple[np.ndarray, np.ndarray | None, float]:
    """ROS map_server `.yaml` plus its image (PGM/PPM/PBM or PNG, decoded by Pillow).

    Keys: `image` (relative to the yaml's folder, or absolute), `resolution` (> 0), `origin`
    ([x, y, yaw]), `negate` (0/1 or a bool), `occupied_thresh` and `free_thresh` (in [0, 1],
    free <= occupied), optional `mode` (`trinary`, the default, `scale` or `raw`). Unknown keys are
    an error. `origin` is checked but not used; `resolution` (metres per cell) is returned.

    A pixel's value is the mean of its 8-bit channels, as ROS 1 map_server computes it (alpha is
    averaged in for `trinary` and left out for `scale`/`raw`). Palette images use their colours,
    grey+alpha counts as RGBA with R = G = B = grey, and images with more than 8 bits a channel are
    rejected. Then, with p = (255 - value) / 255 (or value / 255 when negate), a cell is free if
    p < free_thresh, occupied if p > occupied_thresh, and unknown otherwise; unknown counts as
    blocked (and not known). For a bool grid `scale` differs from `trinary` only in leaving alpha
    out, since its partial occupancies are not free. In `raw` mode the value (255 - value when
    negate) is the occupancy itself and a cell is free when it is 0 (below 1), unknown when it is
    255 (-1 in map_server's int8); the thresholds are not used. In `scale` mode every cell counts
    as known.

    Orientation: image row 0 (the top of the picture) is grid row 0. map_server flips the rows so
    that its row 0 is the bottom; we keep the picture's orientation so the grid looks like the file.
    """
    doc = _ros_doc(path, label)
    negate, occupied_thresh, free_thresh, mode = _ros_fields(doc, label)
    image = path.parent / doc["image"]  # an absolute `image` replaces the folder
    if not image.is_file():
        raise MapError(f"{label}: image file {image} does not exist")
    value = _pixel_values(image, include_alpha=mode == "trinary", label=label)
    resolution = float(doc["resolution"])
    if mode == "raw":
        occupancy = 255.0 - value if negate else value
        return occupancy >= 1.0, occupancy != 255.0, resolution
    p = value / 255.0 if negate else (255.0 - value) / 255.0
    known = (p < free_thresh) | (p > occupied_thresh) if mode == "trinary" else None
    return ~(p < free_thresh), known, resolution


def _ros_doc(path: Path, label: str) -> dict:
    """The yaml's keys, checked for presence (required ones) and absence (unknown ones)."""
    try:
        doc = yaml.safe_load(_read_text(path, label))
    except yaml.YAMLError as e:
        raise MapError(f"{label}: not valid YAML: {e}") from e
    if not isinstance(doc, dict):
        raise MapError(f"{label}: expected a mapping of keys, got {type(doc).__name__}")
    missing = [key for key in _ROS_REQUIRED if key not in doc]
    if missing:
        raise MapError(f"{label}: missing required key(s) {', '.join(missing)}")
    unknown = sorted(str(key) for key in doc if key not in (*_ROS_REQUIRED, "mode"))
    if unknown:
        raise MapError(f"{label}: unknown key(s) {', '.join(unknown)}")
    return doc


def _ros_fields(doc: dict, label: str) -> tuple[bool, float, float, str]:
    """Check the yaml's values; return (negate, occupied_thresh, free_thresh, mode)."""
    if not isinstance(doc["image"], str) or not doc["image"]:
        raise MapError(f"{label}: image must be a non-empty path string, got {doc['image']!r}")
    if _finite(doc["resolution"], "resolution", label) <= 0:
        raise MapError(f"{label}: resolution must be > 0, got {doc['resolution']!r}")
    origin = doc["origin"]
    if not isinstance(origin, list) or len(origin) != 3:
        raise MapError(f"{label}: origin must be a list [x, y, yaw], got {origin!r}")
    for value in origin:
        _finite(value, "origin", label)
    negate = doc["negate"]
    if not isinstance(negate, int) or negate not in (0, 1):
        raise MapError(f"{label}: negate must be 0 or 1, got {negate!r}")
    occupied_thresh = _finite(doc["occupied_thresh"], "occupied_thresh", label)
    free_thresh = _finite(doc["free_thresh"], "free_thresh", label)
    for key, value in (("occupied_thresh", occupied_thresh), ("free_thresh", free_thresh)):
        if not 0.0 <= value <= 1.0:
            raise MapError(f"{label}: {key} must be in [0, 1], got {value!r}")
    if free_thresh > occupied_thresh:
        raise MapError(
            f"{label}: free_thresh {free_thresh} must not exceed occupied_thresh {occupied_thresh}"
        )
    mode = doc.get("mode", "trinary")
    if mode not in _ROS_MODES:
        raise MapError(f"{label}: mode must be one of {', '.join(_ROS_MODES)}, got {mode!r}")
    return bool(negate), occupied_thresh, free_thresh, mode


def _finite(value: object, key: str, label: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise MapError(f"{label}: {key} must be a finite number, got {value!r}")
    return float(value)


def _pixel_values(image: Path, include_alpha: bool, label: str) -> np.ndarray:
    """(rows, cols) float64 mean of each pixel's 8-bit channels: sum / count, as map_server does."""
    try:
        with Image.open(image, formats=["PPM", "PNG"]) as img:
            img.load()
            mode = img.mode
            has_alpha = mode in ("LA", "PA", "RGBA") or "transparency" in img.info
            target = "RGBA" if has_alpha else "L" if mode in ("1", "L") else "RGB"
            pixels = np.asarray(img.convert(target), dtype=np.float64) if mode in _8BIT else None
    except (OSError, ValueError, SyntaxError, EOFError, Image.DecompressionBombError) as e:
        raise MapError(f"{label}: cannot decode image {image} as PGM/PPM or PNG: {e}") from e
    if pixels is None:
        raise MapError(f"{label}: image {image} has pixel mode {mode}, expected 8 bits a channel")
    if pixels.ndim == 2:
        return pixels
    channels = pixels if include_alpha or not has_alpha else pixels[..., :3]
    return channels.sum(axis=-1) / channels.shape[-1]


def _load_npy(path: Path, label: str) -> np.ndarray:
    """`.npy`: a 2-D bool array, or a 2-D integer array holding only 0 and 1 (1 = blocked).

    Loaded with allow_pickle=False, so object arrays and pickles are rejected, as are floats, other
    values, other ndims and `.npz` archives.
    """
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise MapError(f"{label}: cannot read as a .npy array: {e}") from e
    if not isinstance(array, np.ndarray):
        array.close()
        raise MapError(f"{label}: is an .npz archive, expected a single .npy array")
    if array.ndim != 2:
        raise MapError(f"{label}: array has {array.ndim} dimensions, expected 2")
    if array.dtype.kind == "b":
        return array
    if array.dtype.kind not in "iu":
        raise MapError(f"{label}: array dtype is {array.dtype}, expected bool or 0/1 integers")
    if not np.isin(array, (0, 1)).all():
        raise MapError(f"{label}: integer array holds values other than 0 and 1")
    return array == 1
