"""summary.json carries exactly the fields of docs/design.md, Run summary, and reads back as written."""

from __future__ import annotations

import json

import numpy as np

from comms.messages import TickReport
from deploy.runtime.summary import make_summary, write_summary
from deploy.scenario.config import scenario_from_dict, scenario_to_dict

SCENARIO = scenario_from_dict({"name": "tiny", "seed": 7, "ticks": 3})
PROCESSES = [{"name": "world", "pid": 11}, {"name": "ugv0", "pid": 12}]
# The small run below by hand. Its keys, in order, are the fields every runner writes.
BY_HAND = {
    "scenario": "tiny",
    "scenario_config": scenario_to_dict(SCENARIO),
    "seed": 7,
    "mode": "distributed",
    "ticks": 3,
    "avg_latency": 0.5,
    "latency_per_tick": [0.25, 0.5, 0.75],
    "messages": {
        "sent": 10,
        "delivered": 6,
        "dropped_range": 3,
        "dropped_other": 1,
        "rejected_bad": 4,
    },
    "deadline_misses": 2,
    "restarts": 1,
    "processes": PROCESSES,
    "wall_s": 1.235,
}
FIELDS = list(BY_HAND)


def last_report() -> TickReport:
    return TickReport(
        tick=3,
        avg_latency=0.5,
        ugv_positions=np.zeros((1, 2), dtype=np.int32),
        uav_position=None,
        latency_q=np.zeros((2, 2), dtype=np.uint8),
        links=(),
        sent=10,
        delivered=6,
        dropped_range=3,
        dropped_other=1,
        deadline_misses=2,
        rejected_bad=4,
    )


def test_a_small_run_by_hand():
    per_tick = [np.float64(0.25), 0.5, 0.75]
    summary = make_summary(SCENARIO, "distributed", per_tick, last_report(), 1.23456, PROCESSES, 1)
    assert summary == BY_HAND and list(summary) == FIELDS
    assert all(type(v) is float for v in summary["latency_per_tick"])  # numpy floats are JSON-less
    assert summary["processes"] is not PROCESSES


def test_no_ticks_and_no_report():
    summary = make_summary(SCENARIO, "inprocess", [], None, 0.0)
    assert summary["ticks"] == 0 and summary["avg_latency"] is None
    assert summary["latency_per_tick"] == [] and summary["processes"] == []
    assert summary["messages"] == dict.fromkeys(BY_HAND["messages"], 0)
    assert summary["deadline_misses"] == 0 and summary["restarts"] == 0


def test_extra_fields_come_last():
    summary = make_summary(SCENARIO, "emulated", [1.0], None, 2.0, hosts=["h1"], faults=[])
    assert list(summary) == [*FIELDS, "hosts", "faults"]
    assert summary["hosts"] == ["h1"] and summary["faults"] == []


def test_write_summary_round_trip(tmp_path):
    summary = make_summary(SCENARIO, "inprocess", [0.1, 0.2], last_report(), 0.5)
    path = write_summary(tmp_path, summary)
    assert path == tmp_path / "summary.json"
    text = path.read_text()
    assert text.endswith("}\n")
    back = json.loads(text)
    assert back == summary and list(back) == FIELDS
    assert scenario_from_dict(back["scenario_config"]) == SCENARIO
