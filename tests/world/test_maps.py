"""Tests for world.maps: map files load exactly, bad ones fail naming the file; random maps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from world.maps import (
    MapError,
    coarsen,
    coarsen_factor,
    known_box,
    load_map,
    random_free_cells,
    random_map,
    read_map,
    ros_resolution,
)

DEN312D = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "maps" / "den312d.map"

TINY_MAP = "type octile\nheight 3\nwidth 4\nmap\n.G@S\nOTW.\n....\n"
TINY_EXPECTED = np.array(
    [[0, 0, 1, 0], [1, 1, 1, 0], [0, 0, 0, 0]],
    dtype=bool,
)


def write(path: Path, content: str | bytes) -> Path:
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return path


def ros_yaml(tmp_path: Path, image: str = "m.pgm", name: str = "m.yaml", **overrides) -> Path:
    """A map_server yaml with the usual defaults, any key overridden (None drops it)."""
    keys = {
        "image": image,
        "resolution": 0.05,
        "origin": [0.0, 0.0, 0.0],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
        **overrides,
    }
    lines = [f"{key}: {value}" for key, value in keys.items() if value is not None]
    return write(tmp_path / name, "\n".join(lines) + "\n")


def pgm(values: list[list[int]]) -> bytes:
    """A binary (P5) PGM with maxval 255."""
    rows, cols = len(values), len(values[0])
    return f"P5\n{cols} {rows}\n255\n".encode() + bytes(v for row in values for v in row)


# Pixel values around the default thresholds (free < 0.196 < unknown < 0.65 < occupied):
# p = (255 - v) / 255, so v >= 206 is free, v <= 89 is occupied, 90..205 is unknown.
GREYS = [[255, 206, 205], [90, 89, 0]]
GREYS_BLOCKED = np.array([[0, 0, 1], [1, 1, 1]], dtype=bool)


# --- Moving AI .map -------------------------------------------------------------------------------


def test_movingai_tiny_map_loads_exactly(tmp_path):
    grid = load_map(write(tmp_path / "tiny.map", TINY_MAP))
    assert grid.dtype == bool
    assert grid.flags.c_contiguous
    np.testing.assert_array_equal(grid, TINY_EXPECTED)


def test_movingai_tolerates_crlf_trailing_spaces_and_blank_end(tmp_path):
    text = TINY_MAP.replace("\n", "  \r\n") + "\r\n\n"
    np.testing.assert_array_equal(load_map(write(tmp_path / "crlf.map", text)), TINY_EXPECTED)
    no_final_newline = TINY_MAP.rstrip("\n")
    grid = load_map(write(tmp_path / "nl.map", no_final_newline))
    np.testing.assert_array_equal(grid, TINY_EXPECTED)


def test_den312d_loads_with_its_shape_and_cells():
    grid = load_map(DEN312D)
    assert grid.shape == (81, 65)
    assert grid.dtype == bool
    rows = DEN312D.read_text().splitlines()[4:]
    assert (~grid).sum() == sum(row.count(".") for row in rows)
    assert grid[0].all() and grid[80].all()
    assert not grid[2, 5] and grid[2, 4]
    assert not grid[40, 19] and grid[40, 18]
    assert not grid[3, 52] and grid[3, 51]


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("", "header is incomplete"),
        ("type octile\nheight 3\nwidth 4\n", "header is incomplete"),
        ("height 3\ntype octile\nwidth 4\nmap\n....\n....\n....\n", "line 1"),
        ("type grid\nheight 3\nwidth 4\nmap\n....\n....\n....\n", "line 1"),
        ("type octile\nwidth 4\nheight 3\nmap\n....\n....\n....\n", "line 2"),
        ("type octile\nheight 3\nwidth\nmap\n....\n....\n....\n", "line 3"),
        ("type octile\nheight 3\nwidth 4\nmaps\n....\n....\n....\n", "line 4"),
        ("type octile\nheight three\nwidth 4\nmap\n....\n....\n....\n", "height must be"),
        ("type octile\nheight 3\nwidth 4.0\nmap\n....\n....\n....\n", "width must be"),
        ("type octile\nheight 0\nwidth 4\nmap\n", "height must be"),
        ("type octile\nheight 3\nwidth -4\nmap\n....\n....\n....\n", "width must be"),
        ("type octile\nheight 3\nwidth 4\nmap\n....\n....\n", "has 2 rows, expected height 3"),
        ("type octile\nheight 3\nwidth 4\nmap\n....\n....\n....\n....\n", "has 4 rows"),
        ("type octile\nheight 3\nwidth 4\nmap\n....\n...\n....\n", r"row 1 \(line 6\) has 3 cells"),
        ("type octile\nheight 3\nwidth 4\nmap\n....\n.....\n....\n", "row 1 .* has 5 cells"),
        ("type octile\nheight 3\nwidth 4\nmap\n....\n\n....\n", "row 1 .* has 0 cells"),
        ("type octile\nheight 2\nwidth 4\nmap\n....\n..x.\n", "'x' at row 1, column 2"),
        ("type octile\nheight 1\nwidth 4\nmap\n. ..\n", "' ' at row 0, column 1"),
        ("type octile\nheight 1\nwidth 2\nmap\n@@\n", "no free cell"),
    ],
)
def test_movingai_rejects_malformed(tmp_path, text, reason):
    path = write(tmp_path / "bad.map", text)
    with pytest.raises(MapError, match="bad.map") as info:
        load_map(path)
    assert str(info.value).startswith(str(path))
    assert info.match(reason)


def test_movingai_rejects_undecodable_bytes(tmp_path):
    path = write(tmp_path / "bin.map", b"type octile\nheight 1\nwidth 1\nmap\n\xff\n")
    with pytest.raises(MapError, match="bin.map"):
        load_map(path)


# --- ROS map_server .yaml + image -----------------------------------------------------------------


def test_ros_p5_pgm_thresholds_and_unknown_blocked(tmp_path):
    write(tmp_path / "m.pgm", pgm(GREYS))
    np.testing.assert_array_equal(load_map(ros_yaml(tmp_path)), GREYS_BLOCKED)


def test_ros_negate_flips_meaning(tmp_path):
    # With negate, p = v / 255: v <= 49 is free, v >= 166 occupied.
    write(tmp_path / "m.pgm", pgm([[0, 49, 50], [165, 166, 255]]))
    grid = load_map(ros_yaml(tmp_path, negate=1))
    np.testing.assert_array_equal(grid, [[0, 0, 1], [1, 1, 1]])
    grid_bool = load_map(ros_yaml(tmp_path, negate="true", name="b.yaml"))
    np.testing.assert_array_equal(grid_bool, grid)


def test_ros_thresholds_are_strict(tmp_path):
    # p = 0, 1, 0.8: p == free_thresh is not free.
    write(tmp_path / "m.pgm", pgm([[255, 0, 51]]))
    np.testing.assert_array_equal(
        load_map(ros_yaml(tmp_path, free_thresh=0.8, occupied_thresh=0.9)), [[0, 1, 1]]
    )
    # free_thresh = 1.0 makes every pixel free except pure black (p = 1.0).
    np.testing.assert_array_equal(
        load_map(ros_yaml(tmp_path, free_thresh=1.0, occupied_thresh=1.0, name="one.yaml")),
        [[0, 1, 0]],
    )


def test_ros_p2_ascii_pgm(tmp_path):
    rows = "\n".join(" ".join(str(v) for v in row) for row in GREYS)
    write(tmp_path / "a.pgm", f"P2\n3 2\n255\n{rows}\n")
    np.testing.assert_array_equal(load_map(ros_yaml(tmp_path, image="a.pgm")), GREYS_BLOCKED)


def test_ros_image_rows_keep_picture_orientation(tmp_path):
    write(tmp_path / "m.pgm", pgm([[255, 255], [0, 255]]))
    grid = load_map(ros_yaml(tmp_path))
    assert grid[1, 0] and not grid[0, 0]


def test_ros_absolute_image_path(tmp_path):
    sub = tmp_path / "elsewhere"
    sub.mkdir()
    write(sub / "m.pgm", pgm(GREYS))
    yaml_path = ros_yaml(tmp_path, image=str(sub / "m.pgm"))
    np.testing.assert_array_equal(load_map(yaml_path), GREYS_BLOCKED)


def test_ros_png_grey_and_rgb_average_channels(tmp_path):
    Image.fromarray(np.array(GREYS, dtype=np.uint8), mode="L").save(tmp_path / "g.png")
    np.testing.assert_array_equal(load_map(ros_yaml(tmp_path, image="g.png")), GREYS_BLOCKED)
    # RGB means: (255+255+108)/3 = 206 free, (255+255+105)/3 = 205 unknown, 0 occupied.
    rgb = np.array([[[255, 255, 108], [255, 255, 105], [0, 0, 0]]], dtype=np.uint8)
    Image.fromarray(rgb, mode="RGB").save(tmp_path / "c.png")
    np.testing.assert_array_equal(
        load_map(ros_yaml(tmp_path, image="c.png", name="c.yaml")), [[0, 1, 1]]
    )


def test_ros_alpha_in_trinary_not_in_scale(tmp_path):
    # White, fully transparent: trinary mean (255*3 + 0)/4 = 191.25 -> unknown; scale mean 255.
    rgba = np.array([[[255, 255, 255, 0], [255, 255, 255, 255]]], dtype=np.uint8)
    Image.fromarray(rgba, mode="RGBA").save(tmp_path / "t.png")
    trinary = load_map(ros_yaml(tmp_path, image="t.png"))
    scale = load_map(ros_yaml(tmp_path, image="t.png", mode="scale", name="s.yaml"))
    np.testing.assert_array_equal(trinary, [[1, 0]])
    np.testing.assert_array_equal(scale, [[0, 0]])


def test_ros_raw_mode_value_zero_is_free(tmp_path):
    write(tmp_path / "m.pgm", pgm([[0, 1, 100, 255]]))
    np.testing.assert_array_equal(load_map(ros_yaml(tmp_path, mode="raw")), [[0, 1, 1, 1]])
    np.testing.assert_array_equal(
        load_map(ros_yaml(tmp_path, mode="raw", negate=1, name="n.yaml")), [[1, 1, 1, 0]]
    )


@pytest.mark.parametrize(
    ("overrides", "reason"),
    [
        ({"image": None}, "missing required key.*image"),
        ({"free_thresh": None, "negate": None}, "missing required key.*negate, .*free_thresh"),
        ({"extra": 1}, "unknown key.*extra"),
        ({"image": 3}, "image must be"),
        ({"image": "''"}, "image must be"),
        ({"resolution": "fine"}, "resolution must be"),
        ({"resolution": 0}, "resolution must be > 0"),
        ({"resolution": ".nan"}, "resolution must be"),
        ({"origin": "[0.0, 0.0]"}, "origin must be"),
        ({"origin": "zero"}, "origin must be"),
        ({"origin": "[0.0, x, 0.0]"}, "origin must be"),
        ({"negate": 2}, "negate must be 0 or 1"),
        ({"negate": 0.5}, "negate must be 0 or 1"),
        ({"occupied_thresh": "high"}, "occupied_thresh must be"),
        ({"occupied_thresh": True}, "occupied_thresh must be"),
        ({"occupied_thresh": 1.5}, r"occupied_thresh must be in \[0, 1\]"),
        ({"free_thresh": -0.1}, r"free_thresh must be in \[0, 1\]"),
        ({"free_thresh": 0.7}, "free_thresh 0.7 must not exceed occupied_thresh 0.65"),
        ({"mode": "fuzzy"}, "mode must be one of"),
        ({"image": "absent.pgm"}, "image file .*absent.pgm does not exist"),
    ],
)
def test_ros_rejects_bad_yaml_values(tmp_path, overrides, reason):
    write(tmp_path / "m.pgm", pgm(GREYS))
    path = ros_yaml(tmp_path, name="bad.yaml", **overrides)
    with pytest.raises(MapError, match="bad.yaml") as info:
        load_map(path)
    assert str(info.value).startswith(str(path))
    assert info.match(reason)


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("image: [unclosed\n", "not valid YAML"),
        ("key: value\n  - broken: [\n", "not valid YAML"),
        ("- a\n- b\n", "expected a mapping.*list"),
        ("just a string\n", "expected a mapping.*str"),
        ("", "expected a mapping.*NoneType"),
    ],
)
def test_ros_rejects_unparsable_yaml(tmp_path, text, reason):
    path = write(tmp_path / "bad.yaml", text)
    with pytest.raises(MapError, match="bad.yaml") as info:
        load_map(path)
    assert info.match(reason)


@pytest.mark.parametrize(
    ("image", "content", "reason"),
    [
        ("m.pgm", b"not an image at all", "cannot decode image"),
        ("m.pgm", b"P5\n3 2\n255\n\x00\x01", "cannot decode image"),
        ("m.png", b"\x89PNG\r\n\x1a\n garbage", "cannot decode image"),
        ("m.pgm", b"P5\n2 1\n65535\n\x00\x00\xff\xff", "pixel mode"),
        ("m.pgm", pgm([[0, 0], [0, 0]]), "no free cell"),
    ],
)
def test_ros_rejects_bad_images(tmp_path, image, content, reason):
    write(tmp_path / image, content)
    path = ros_yaml(tmp_path, image=image, name="bad.yaml")
    with pytest.raises(MapError, match="bad.yaml") as info:
        load_map(path)
    assert info.match(reason)


def test_ros_rejects_other_image_formats(tmp_path):
    Image.fromarray(np.full((2, 2), 255, dtype=np.uint8)).save(tmp_path / "m.bmp")
    with pytest.raises(MapError, match="bad.yaml"):
        load_map(ros_yaml(tmp_path, image="m.bmp", name="bad.yaml"))


# --- .npy -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [bool, np.int8, np.uint8, np.int64])
def test_npy_bool_and_zero_one_integers(tmp_path, dtype):
    expected = np.array([[0, 1, 0], [1, 1, 0]], dtype=bool)
    np.save(tmp_path / "m.npy", expected.astype(dtype))
    grid = load_map(tmp_path / "m.npy")
    assert grid.dtype == bool
    np.testing.assert_array_equal(grid, expected)


def test_npy_fortran_order_is_returned_c_contiguous(tmp_path):
    expected = np.asfortranarray(np.array([[0, 1, 0], [1, 1, 0]], dtype=bool))
    np.save(tmp_path / "f.npy", expected)
    grid = load_map(tmp_path / "f.npy")
    assert grid.flags.c_contiguous
    np.testing.assert_array_equal(grid, expected)


@pytest.mark.parametrize(
    ("array", "reason"),
    [
        (np.zeros(4, dtype=bool), "1 dimensions, expected 2"),
        (np.zeros((2, 2, 2), dtype=bool), "3 dimensions"),
        (np.zeros((2, 2), dtype=np.float64), "dtype is float64"),
        (np.array([[0, 2], [1, 0]]), "values other than 0 and 1"),
        (np.array([[0, -1], [1, 0]]), "values other than 0 and 1"),
        (np.array([["a", "b"]]), "dtype is <U1"),
        (np.ones((2, 3), dtype=bool), "no free cell"),
        (np.zeros((0, 3), dtype=bool), "no free cell"),
    ],
)
def test_npy_rejects_wrong_arrays(tmp_path, array, reason):
    np.save(tmp_path / "bad.npy", array)
    with pytest.raises(MapError, match="bad.npy") as info:
        load_map(tmp_path / "bad.npy")
    assert info.match(reason)


def test_npy_rejects_object_arrays_and_garbage(tmp_path):
    np.save(tmp_path / "obj.npy", np.array([[None, 1]], dtype=object), allow_pickle=True)
    with pytest.raises(MapError, match="obj.npy"):
        load_map(tmp_path / "obj.npy")
    write(tmp_path / "junk.npy", b"\x93NUMPY garbage")
    with pytest.raises(MapError, match="junk.npy"):
        load_map(tmp_path / "junk.npy")
    write(tmp_path / "empty.npy", b"")
    with pytest.raises(MapError, match="empty.npy"):
        load_map(tmp_path / "empty.npy")
    np.savez(tmp_path / "arch.npz", a=np.zeros((2, 2), dtype=bool))
    (tmp_path / "arch.npz").rename(tmp_path / "arch.npy")
    with pytest.raises(MapError, match="arch.npy.*npz"):
        load_map(tmp_path / "arch.npy")


# --- metric maps: what map_saver writes, cropping to the known area, coarsening ----------------

# map_saver (ROS 1) writes trinary PGMs: 254 free, 0 occupied, 205 unknown, and a comment line.
FREE, OCCUPIED, UNKNOWN = 254, 0, 205


def map_saver_pgm(values: list[list[int]]) -> bytes:
    rows, cols = len(values), len(values[0])
    header = f"P5\n# CREATOR: map_saver.cpp 0.050 m/pix\n{cols} {rows}\n255\n".encode()
    return header + bytes(v for row in values for v in row)


def test_map_saver_pgm_reads_with_unknown_cells_and_resolution(tmp_path):
    F, B, U = FREE, OCCUPIED, UNKNOWN
    write(tmp_path / "m.pgm", map_saver_pgm([[U, U, U, U], [U, B, F, U], [U, F, F, U]]))
    read = read_map(ros_yaml(tmp_path, origin=[-10.0, -10.0, 0.0]))
    np.testing.assert_array_equal(read.occupancy, [[1, 1, 1, 1], [1, 1, 0, 1], [1, 0, 0, 1]])
    np.testing.assert_array_equal(read.known, [[0, 0, 0, 0], [0, 1, 1, 0], [0, 1, 1, 0]])
    assert read.resolution == 0.05
    assert ros_resolution(tmp_path / "m.yaml") == 0.05
    movingai = read_map(write(tmp_path / "tiny.map", TINY_MAP))
    assert movingai.known.all() and movingai.resolution is None


def test_known_box_is_the_bounding_box_plus_the_margin_clipped():
    known = np.zeros((10, 12), dtype=bool)
    known[3, 4] = known[6, 8] = True
    assert known_box(known, 0) == (slice(3, 7), slice(4, 9))
    assert known_box(known, 2) == (slice(1, 9), slice(2, 11))
    assert known_box(known, 5) == (slice(0, 10), slice(0, 12))  # clipped to the grid
    with pytest.raises(MapError, match="no known cell"):
        known_box(np.zeros((3, 3), dtype=bool), 1)


def test_coarsen_blocks_a_cell_if_any_fine_cell_is_blocked():
    fine = np.zeros((5, 6), dtype=bool)
    fine[0, 1] = True  # coarse (0, 0)
    fine[3, 5] = True  # coarse (1, 2)
    coarse = coarsen(fine, 2)
    # 5 rows make 3 coarse rows; the third reaches past the edge, so it is blocked.
    np.testing.assert_array_equal(coarse, [[1, 0, 0], [0, 0, 1], [1, 1, 1]])
    np.testing.assert_array_equal(coarsen(fine, 1), fine)
    np.testing.assert_array_equal(coarsen(np.zeros((4, 4), dtype=bool), 2), np.zeros((2, 2)))
    assert coarsen(np.zeros((6, 6), dtype=bool), 3).flags.c_contiguous


def test_coarsen_factor_takes_whole_multiples_only():
    assert coarsen_factor(0.05, 0.25) == 5
    assert coarsen_factor(0.05, 0.15) == 3  # 2.9999999999999996 in floats
    assert coarsen_factor(0.05, 0.05) == 1
    with pytest.raises(MapError, match=r"whole multiple of the map's resolution \(0.05 m\).*2.4"):
        coarsen_factor(0.05, 0.12)
    with pytest.raises(MapError, match="whole multiple"):
        coarsen_factor(0.05, 0.02)


# --- dispatch -------------------------------------------------------------------------------------


def test_unknown_extension_and_missing_file(tmp_path):
    with pytest.raises(MapError, match="m.txt.*unknown map extension"):
        load_map(write(tmp_path / "m.txt", TINY_MAP))
    for name in ("gone.map", "gone.yaml", "gone.npy"):
        with pytest.raises(MapError, match=f"{name}: no such file"):
            load_map(tmp_path / name)
    (tmp_path / "dir.map").mkdir()
    with pytest.raises(MapError, match="dir.map"):
        load_map(tmp_path / "dir.map")


def test_extension_is_case_insensitive_and_str_paths_work(tmp_path):
    path = write(tmp_path / "UP.MAP", TINY_MAP)
    np.testing.assert_array_equal(load_map(str(path)), TINY_EXPECTED)


# --- random maps ----------------------------------------------------------------------------------

sides = st.tuples(st.integers(1, 6), st.integers(0, 3)).map(lambda t: (t[0], t[0] + t[1]))


@settings(max_examples=40, deadline=None)
@given(
    rows=st.integers(40, 60),
    cols=st.integers(40, 60),
    obstacles=st.integers(0, 5),
    side=sides,
    seed=st.integers(0, 2**32 - 1),
)
def test_random_map_properties(rows, cols, obstacles, side, seed):
    lo, hi = side
    grid = random_map(rows, cols, obstacles, side, np.random.default_rng(seed))
    assert grid.shape == (rows, cols)
    assert grid.dtype == bool
    assert obstacles * lo * lo <= grid.sum() <= obstacles * hi * hi
    again = random_map(rows, cols, obstacles, side, np.random.default_rng(seed))
    np.testing.assert_array_equal(grid, again)


def test_random_map_raises_when_obstacles_cannot_fit():
    with pytest.raises(MapError, match="only 1 of 3 obstacles"):
        random_map(6, 6, 3, (5, 5), np.random.default_rng(0), max_tries=2_000)
    with pytest.raises(MapError, match="cannot fit"):
        random_map(6, 6, 1, (7, 9), np.random.default_rng(0))
    with pytest.raises(MapError, match="obstacle_side"):
        random_map(6, 6, 1, (3, 2), np.random.default_rng(0))


def test_random_free_cells_are_free_and_distinct():
    grid = random_map(20, 20, 4, (2, 4), np.random.default_rng(1))
    cells = random_free_cells(grid, 30, np.random.default_rng(2))
    assert cells.shape == (30, 2) and cells.dtype == np.int64
    assert not grid[cells[:, 0], cells[:, 1]].any()
    assert len({tuple(c) for c in cells}) == 30
    with pytest.raises(MapError, match="no free cell"):
        random_free_cells(np.ones((2, 2), dtype=bool), 1, np.random.default_rng(0))
