"""Fault schedules (parsed, checked, carried out in tick order) and agent placement."""

from __future__ import annotations

import pytest

from deploy.runtime.emulate import PlacementError, read_placement, round_robin
from deploy.runtime.faults import (
    FaultError,
    FaultRunner,
    KillHost,
    Operations,
    Partition,
    check_faults,
    parse_kill,
    parse_partition,
    schedule,
)

HOSTS = ["h0", "h1", "h2", "h3"]
AGENTS = ["ugv-0", "ugv-1", "ugv-2", "ugv-3", "ugv-4", "uav"]


def test_parse_faults():
    assert parse_partition("h2:100:60") == Partition("h2", 100, 60)
    assert parse_kill("h3:150:40") == KillHost("h3", 150, 40)
    for bad in ("h2:100", "h2:x:60", ":1:2", "h2:1:2:3", "h2:-1:5"):
        with pytest.raises(FaultError, match="--partition"):
            parse_partition(bad)
    with pytest.raises(FaultError, match="at least 1"):
        parse_partition("h2:10:0")
    with pytest.raises(FaultError, match="--kill-host.*RESTART_AFTER"):
        parse_kill("h2:10:0")


def test_check_faults():
    check_faults([Partition("h0", 5, 5), KillHost("h1", 10, 5), KillHost("h0", 5, 5)], HOSTS, 100)
    with pytest.raises(FaultError, match="no host 'h9'"):
        check_faults([Partition("h9", 5, 5)], HOSTS, 100)
    with pytest.raises(FaultError, match="past the run"):
        check_faults([Partition("h1", 100, 5)], HOSTS, 100)


def test_schedule_orders_by_tick_heals_first():
    p, k = Partition("h1", 10, 5), KillHost("h2", 15, 3)
    actions = [(a.tick, a.what) for a in schedule([k, p, Partition("h3", 15, 1)])]
    assert actions == [(10, "cut"), (15, "heal"), (15, "cut"), (15, "kill"), (16, "heal"),
                       (18, "restart")]  # fmt: skip


class FakeNet:
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def ops(self) -> Operations:
        return Operations(
            set_link=lambda h, up: self.calls.append(("link", h, up)),
            kill_host=lambda h: self.calls.append(("kill", h)),
            start_host=lambda h: self.calls.append(("start", h)),
        )


def test_runner_carries_out_at_the_ticks_it_sees_and_records():
    net = FakeNet()
    runner = FaultRunner([Partition("h2", 100, 60), KillHost("h3", 150, 40)], net.ops())
    for tick in (1, 99):
        runner.on_tick(tick)
    assert net.calls == []
    runner.on_tick(102)  # the world's reports can skip ticks: carried out at the first seen
    assert net.calls == [("link", "h2", False)]
    runner.on_tick(165)
    assert net.calls[-2:] == [("kill", "h3"), ("link", "h2", True)]  # in tick order
    runner.on_tick(190)
    assert net.calls[-1] == ("start", "h3")
    assert runner.done == [
        {"kind": "partition", "host": "h2", "tick": 102, "ticks": 63},
        {"kind": "kill-host", "host": "h3", "tick": 165, "ticks": 25},
    ]


def test_runner_finish_heals_what_the_run_did_not_reach():
    net = FakeNet()
    runner = FaultRunner([Partition("h1", 10, 100)], net.ops())
    runner.on_tick(10)
    runner.finish(50)
    assert net.calls == [("link", "h1", False), ("link", "h1", True)]
    assert runner.done == [
        {"kind": "partition", "host": "h1", "tick": 10, "ticks": 40, "ended_by": "end of run"}
    ]


def test_round_robin_over_agent_hosts():
    assert round_robin(AGENTS, HOSTS[:3]) == {
        "h0": [],
        "h1": ["ugv-0", "ugv-2", "ugv-4"],
        "h2": ["ugv-1", "ugv-3", "uav"],
    }
    assert round_robin(AGENTS, ["h0"]) == {"h0": AGENTS}


def test_placement_file(tmp_path):
    path = tmp_path / "place.toml"
    path.write_text('h0 = ["uav"]\nh1 = ["ugv-0", "ugv-1"]\nh3 = ["ugv-2", "ugv-3", "ugv-4"]\n')
    assert read_placement(path, AGENTS, HOSTS) == {
        "h0": ["uav"],
        "h1": ["ugv-0", "ugv-1"],
        "h2": [],
        "h3": ["ugv-2", "ugv-3", "ugv-4"],
    }
    cases = {
        'h9 = ["uav"]': "h9: no such host",
        'h1 = "uav"': "expected a list",
        'h1 = ["ugv-9"]': "no agent 'ugv-9'",
        'h1 = ["uav"]\nh2 = ["uav"]': "uav is placed on both h1 and h2",
        'h1 = ["uav"]': "ugv-0, ugv-1, ugv-2, ugv-3, ugv-4 placed on no host",
        "h1 = [": "cannot read",
    }
    for text, message in cases.items():
        path.write_text(text)
        with pytest.raises(PlacementError, match=message):
            read_placement(path, AGENTS, HOSTS)
