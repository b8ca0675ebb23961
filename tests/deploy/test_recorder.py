"""The recorder on its own: what each report and telemetry message becomes in the .rrd."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.uav.heatmap import weight_heatmap
from comms.messages import Telemetry, TickReport
from deploy.output.recorder import (
    Recorder,
    belief_error,
    belief_errors,
    heatmap_image,
    latency_image,
)


def _rrd(*args) -> str:
    rerun = Path(sys.executable).with_name("rerun")
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    done = subprocess.run([rerun, "rrd", *map(str, args)], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return done.stdout


def _report(tick: int, positions) -> TickReport:
    return TickReport(
        tick, 0.25 * tick, np.array(positions, np.int32), (1, 1), np.zeros((6, 6), np.uint8),
        (("ugv-0", "ugv-1"),), sent=tick, delivered=tick, dropped_range=0, dropped_other=0,
    )  # fmt: skip


def test_belief_error_is_the_mean_distance_to_the_other_robots():
    truth = np.array([[0, 0], [3, 4]])
    # ugv-0 believes itself at (0, 0) and ugv-1 at (0, 0) and (6, 8): 5 cells off on average;
    # its own row does not count.
    particles = np.array([[[9, 9], [9, 9]], [[0, 0], [6, 8]]])
    assert belief_error(Telemetry("ugv-0", 1, particles=particles), truth) == 5.0
    # The UAV tracks every UGV: both rows count.
    uav = belief_error(Telemetry("uav", 1, particles=particles), truth)
    assert uav == pytest.approx((np.hypot(9, 9) + 5.0) / 2)
    assert belief_error(Telemetry("uav", 1, belief_error=2.5), truth) == 2.5
    assert belief_error(Telemetry("ugv-0", 1), truth) == -1.0  # no position belief


@st.composite
def _telemetry_groups(draw):
    """A tick's truth, and telemetry of every kind belief_error tells apart: the UAV, UGVs in
    and out of the team, filters of the team's size or another, empty ones, a known error."""
    n = draw(st.integers(1, 12))
    coord = st.integers(0, 30) | st.integers(0, 60_000)  # squares past int32, too
    truth = np.array(draw(st.lists(st.tuples(coord, coord), min_size=n, max_size=n)), np.int32)
    group = []
    for _ in range(draw(st.integers(0, 6))):
        agent = draw(st.sampled_from(["uav", *(f"ugv-{k}" for k in range(n + 1))]))
        rows = draw(st.sampled_from([n, n, n, n + 1]))
        per = draw(st.sampled_from([0, 3, 5, 9, 17]))  # past numpy's 8-item unrolled sums
        values = st.integers(-5, 35) | st.integers(-60_000, 60_000)
        particles = np.array(draw(st.lists(values, min_size=rows * per * 2,
                                           max_size=rows * per * 2)), np.int32)  # fmt: skip
        known = draw(st.sampled_from([-1.0, -1.0, -1.0, 1.5]))
        group.append(Telemetry(agent, 1, particles=particles.reshape(rows, per, 2),
                               belief_error=known))  # fmt: skip
    return group, truth


@settings(max_examples=200, deadline=None)
@given(_telemetry_groups())
def test_belief_errors_in_one_pass_are_each_ones_own_bits(case):
    group, truth = case
    assert belief_errors(group, truth) == [belief_error(t, truth) for t in group]


def test_latency_image_greens_free_cells_and_reds_obstacles():
    occupancy = np.array([[False, True]])
    img = latency_image(np.array([[255, 0]], np.uint8), occupancy)
    assert img.tolist() == [[[0, 0, 0], [200, 30, 30]]]


def test_a_recording_holds_every_entity_once_a_tick(tmp_path):
    occupancy = np.zeros((6, 6), bool)
    occupancy[2, 2] = True
    rec = Recorder(tmp_path / "r.rrd", "run-r", occupancy, ["ugv-0", "ugv-1", "uav"], 2.0, 3)
    tel = [
        Telemetry("ugv-0", 0, 0.01, path=np.array([[0, 0], [0, 1]], np.int32),
                  particles=np.zeros((2, 4, 2), np.int32)),
        Telemetry("uav", 0, 0.002, particles=np.ones((2, 4, 2), np.int32),
                  weights=np.full(2, 0.5)),
    ]  # fmt: skip
    rec.log_tick(_report(1, [[0, 0], [5, 5]]), tel)
    rec.log_tick(_report(2, [[0, 1], [5, 5]]))  # ugv-1 held still: not logged again
    rec.close()
    _rrd("verify", tmp_path / "r.rrd")
    listing = _rrd("print", "-v", tmp_path / "r.rrd")

    def rows(entity: str, component: str) -> int:
        column = f"- {entity} - data columns: [{entity}@{component}"
        return sum(int(line.split(" with ")[1].split()[0]) for line in listing.splitlines()
                   if column in line)  # fmt: skip

    assert rows("/metrics/avg_latency", "Scalars") == 2
    assert rows("/world/latency", "Image:buffer") == 2  # its format once, static
    for image in ("/world/latency", "/uav/heatmap"):
        assert rows(image, "Image:draw_order") == 1  # with its format: static
    assert rows("/uav/heatmap", "Image:buffer") == 1  # the UAV's particles stood still at tick 2
    assert rows("/ugv/0", "Points2D:positions") == 2 and rows("/ugv/1", "Points2D:positions") == 1
    assert rows("/ugv/0/plan", "LineStrips2D:strips") == 1
    assert rows("/uav/particles", "Points2D:positions") == 1
    for static in ("/world/occupancy", "/ugv/1/vision", "/uav/fov", "/comms/links"):
        assert static in listing, static


def test_rows_batched_as_columns_are_each_recorded_once(tmp_path, monkeypatch):
    """What changes per tick is sent as columns every BATCH ticks: rows kept across batches, a
    clear between them and what is left at close all land, once each, at their own ticks."""
    import deploy.output.recorder as recorder

    monkeypatch.setattr(recorder, "BATCH", 3)
    occupancy = np.zeros((6, 6), bool)
    rec = Recorder(tmp_path / "b.rrd", "run-b", occupancy, ["ugv-0", "ugv-1", "uav"], 2.0, 3)
    for tick in range(1, 8):  # ugv-0 moves every tick; no links at ticks 4 and 5
        report = _report(tick, [[0, tick % 6], [5, 5]])
        rec.log_tick(dataclasses.replace(report, links=() if tick in (4, 5) else report.links))
    rec.close()
    listing = _rrd("print", "-v", tmp_path / "b.rrd")

    def rows(entity: str, component: str) -> int:
        column = f"- {entity} - data columns: [{entity}@{component}"
        return sum(int(line.split(" with ")[1].split()[0]) for line in listing.splitlines()
                   if column in line)  # fmt: skip

    assert rows("/ugv/0", "Points2D:positions") == 7 and rows("/ugv/1", "Points2D:positions") == 1
    assert rows("/ugv/0/trail", "LineStrips2D:strips") == 7
    assert rows("/ugv/0/vision", "Ellipses2D:centers") == 7
    assert rows("/comms/links", "LineStrips2D:strips") == 5  # ticks 1-3, 6 and 7
    assert rows("/comms/links", "Clear:is_recursive") == 1  # tick 4 (5 is unchanged)
    latency = _series(_rrd("print", "-vvv", tmp_path / "b.rrd"), "/metrics/avg_latency")
    assert latency == {tick: 0.25 * tick for tick in range(1, 8)}


@pytest.mark.parametrize("columns", [True, False], ids=["small, as columns", "large, a tick"])
def test_each_tick_s_latency_image_is_recorded_with_its_format(tmp_path, monkeypatch, columns):
    """An image up to IMAGE_COLUMN_BYTES goes as columns with its format once, static; a larger
    one as an rr.Image a tick. Either way each tick holds its own pixels."""
    from rerun.chunk import RrdReader

    import deploy.output.recorder as recorder

    if not columns:
        monkeypatch.setattr(recorder, "IMAGE_COLUMN_BYTES", 0)
    occupancy = np.zeros((6, 6), bool)
    occupancy[2, 2] = True
    rec = Recorder(tmp_path / "i.rrd", "run-i", occupancy, ["ugv-0", "ugv-1"], 2.0, None)
    reports = []
    for tick in (1, 2, 3):
        latency = np.full((6, 6), 40 * tick, np.uint8)
        reports.append(dataclasses.replace(_report(tick, [[0, 0], [5, 5]]), latency_q=latency))
        rec.log_tick(reports[-1])
    rec.close()
    pixels, formats = {}, []
    for chunk in RrdReader(tmp_path / "i.rrd").stream().to_chunks():
        if str(chunk.entity_path) != "/world/latency":
            continue
        batch = chunk.to_record_batch()
        wanted = [n for n in batch.schema.names if n == "tick" or n.startswith("Image:")]
        for row in batch.select(wanted).to_pylist():
            if row.get("Image:buffer") is not None:
                pixels[row["tick"]] = bytes(row["Image:buffer"][0])
            if row.get("Image:format") is not None:
                formats.append((chunk.is_static, row["Image:format"][0]["width"]))
    assert pixels == {r.tick: latency_image(r.latency_q, occupancy).tobytes() for r in reports}
    assert formats == ([(True, 6)] if columns else [(False, 6)] * 3)


def test_rows_are_sent_early_once_they_reach_the_byte_cap(tmp_path, monkeypatch):
    import deploy.output.recorder as recorder

    occupancy = np.zeros((6, 6), bool)
    tel = [Telemetry("ugv-0", 0, particles=np.zeros((2, 50, 2), np.int32))]  # 800 bytes a tick
    sent = []
    for cap in (1 << 20, 1000):
        monkeypatch.setattr(recorder, "BATCH_BYTES", cap)
        rec = Recorder(tmp_path / f"c{cap}.rrd", "run-c", occupancy, ["ugv-0", "ugv-1"], 2.0, None)
        rec.log_tick(_report(1, [[0, 0], [5, 5]]), tel)
        sent.append(rec._kept_bytes)
        rec.close()
    assert sent[0] > 1000 and sent[1] == 0  # kept under a large cap, sent under a small one


# --- the default layout, and what the per-tick series add up to ----------------------------------


def _views(container) -> list:
    """Every view under a blueprint container, depth first."""
    out = []
    for item in container.contents:
        out += _views(item) if hasattr(item, "contents") and hasattr(item, "kind") else [item]
    return out


def test_default_blueprint_has_one_plot_per_quantity():
    from deploy.output.layout import blueprint

    root = blueprint(l_max=2.0).root_container
    views = {v.name: v for v in _views(root)}
    assert list(views) == ["map", "average latency", "belief error (cells)",
                           "radio (messages per tick)", "planning time (ms)"]  # fmt: skip
    assert str(views["map"].origin) == "/" and "/world/**" in str(views["map"].contents)
    assert str(views["average latency"].origin) == "/metrics/avg_latency"
    assert str(views["radio (messages per tick)"].origin) == "/metrics/radio"
    assert str(views["planning time (ms)"].origin) == "/metrics/planning"
    belief = str(views["belief error (cells)"].contents)
    assert "/metrics/belief_error" in belief and "/metrics/uav_belief_error" in belief
    assert root.column_shares is not None  # the map gets the larger share
    emulated = {v.name for v in _views(blueprint(1.0, ["h1", "h2"]).root_container)}
    assert "network (bytes per tick)" in emulated


def _series(listing: str, entity: str) -> dict[int, float]:
    """tick -> value of the Scalars of `entity` in `rerun rrd print -vvv` output."""
    out, current = {}, None
    for line in listing.splitlines():
        if "* entity_path:" in line:
            current = line.split("* entity_path:")[1].strip(" │")
        elif current == entity and line.startswith("│ │ row_"):
            cells = [c.strip(" │") for c in line.split("┆")]  # row id, [log time,] tick, value
            if len(cells) >= 3 and cells[-2].isdigit():
                out[int(cells[-2])] = float(cells[-1].strip("[]"))
    return out


def test_per_tick_radio_series_sum_to_the_summary_totals(tmp_path):
    from deploy.runtime.local import run_inprocess
    from deploy.scenario.config import load_scenario

    sc = load_scenario("paper-ugv", ["ticks=40", 'ugv.planner="random"', 'uav.policy="greedy"'])
    summary = run_inprocess(sc, tmp_path, progress=False)
    listing = _rrd("print", "-vvv", tmp_path / "run.rrd")
    for what in ("sent", "delivered", "dropped_range", "dropped_other"):
        per_tick = _series(listing, f"/metrics/radio/{what}")
        assert sorted(per_tick) == list(range(1, 41)), what
        assert sum(per_tick.values()) == summary["messages"][what], what
    assert summary["messages"]["dropped_range"] > 0
    latency = _series(listing, "/metrics/avg_latency")
    assert [latency[t] for t in range(1, 41)] == summary["latency_per_tick"]


def test_replay_compares_two_runs(tmp_path):
    from deploy.cli import main

    for name, planner in (("a", "random"), ("b", "vpm")):
        out = tmp_path / name
        assert main(["run", "--inprocess", "--no-progress", "--ticks", "20", "--out", str(out),
                     "--set", f'ugv.planner="{planner}"']) == 0  # fmt: skip
    target = tmp_path / "compare.rrd"
    rrds = [str(tmp_path / n / "run.rrd") for n in ("a", "b")]
    assert main(["replay", *rrds, "--save", str(target)]) == 0
    _rrd("verify", target)
    listing = _rrd("print", "-vvv", target)
    a = _series(listing, "/compare/avg_latency/run0")
    mean_b = _series(listing, "/compare/mean_latency/run1")
    assert sorted(a) == list(range(1, 21)) and sorted(mean_b) == list(range(1, 21))
    import json

    lat_a = json.loads((tmp_path / "a" / "summary.json").read_text())["latency_per_tick"]
    lat_b = json.loads((tmp_path / "b" / "summary.json").read_text())["latency_per_tick"]
    assert [a[t] for t in range(1, 21)] == lat_a
    assert mean_b[20] == pytest.approx(sum(lat_b) / 20)
    # Nothing to compare with, or no summary beside a recording: one clear line, exit code 2.
    assert main(["replay", rrds[0], "--save", str(target)]) == 2
    (tmp_path / "b" / "summary.json").unlink()
    assert main(["replay", *rrds, "--save", str(target)]) == 2


def test_trail_length_is_a_setting(tmp_path):
    from deploy.scenario.config import load_scenario

    assert load_scenario("paper-ugv", ["record.trail_ticks=7"]).record.trail_ticks == 7
    occupancy = np.zeros((6, 6), bool)
    counts = {}
    for trail in (0, 2):
        rec = Recorder(tmp_path / f"t{trail}.rrd", "r", occupancy, ["ugv-0"], 2.0, None,
                       trail_ticks=trail)  # fmt: skip
        for tick in range(1, 5):
            rec.log_tick(_report(tick, [[0, tick], [5, 5]]))
        assert all(len(t) <= trail for t in rec._trails.values())
        rec.close()
        listing = _rrd("print", "-v", tmp_path / f"t{trail}.rrd")
        column = "- /ugv/0/trail - data columns: [/ugv/0/trail@LineStrips2D:strips"
        counts[trail] = sum(
            int(line.split(" with ")[1].split()[0])
            for line in listing.splitlines()
            if column in line
        )
    assert counts == {0: 0, 2: 4}


def test_trails_go_on_from_a_kept_state_as_they_were(tmp_path):
    occupancy = np.zeros((6, 6), bool)
    rec = Recorder(tmp_path / "a.rrd", "r", occupancy, ["ugv-0"], 2.0, None, trail_ticks=3)
    for tick in range(1, 6):  # ugv-0 walks along row 0
        rec.log_tick(_report(tick, [[0, tick], [5, 5]]))
    state = rec.state()
    rec.close()
    want = np.array([[3.5, 0.5], [4.5, 0.5], [5.5, 0.5]], np.float32)  # (x, y) cell centres
    assert state["trails"]["ugv/0"] == want.tobytes()
    for trail in (3, 2, 0):  # the same setting, a shorter one, none
        again = Recorder(tmp_path / f"b{trail}.rrd", "r", occupancy, ["ugv-0"], 2.0, None,
                         trail_ticks=trail)  # fmt: skip
        again.follow(None, state)
        if trail:
            assert again._trails["ugv/0"].points().tobytes() == want[-trail:].tobytes()
        else:
            assert all(len(t) == 0 for t in again._trails.values())
        again.log_tick(_report(6, [[1, 5], [5, 5]]))
        again.close()


@pytest.mark.parametrize("shape,cell", [((50, 50), 10), ((47, 61), 10), ((23, 9), 4), ((5, 5), 7)])
def test_the_heatmap_is_each_square_s_alpha_at_every_cell_of_it(shape, cell):
    rng = np.random.default_rng(cell)
    particles = rng.integers(0, min(shape), size=(4, 10, 2))  # 4 robots' particles
    weights = rng.random(4)
    img = heatmap_image(particles, weights, cell, shape)
    coarse = weight_heatmap(particles, weights, shape, cell)
    fine = np.kron(coarse / coarse.max(), np.ones((cell, cell)))[: shape[0], : shape[1]]
    assert img.shape == (*shape, 4) and img.dtype == np.uint8
    assert (img[..., 3] == np.round(160 * fine).astype(np.uint8)).all()
    assert (img[..., 0] == 255).all() and (img[..., 1] == 120).all() and (img[..., 2] == 0).all()
