"""The run spec a host fetches from the world: the same scenario and map, or a clear refusal."""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest

from comms.keys import Keys
from comms.messages import RunFile, decode, encode
from comms.session import free_port, loopback_endpoint, open_client, open_host_router, open_router
from comms.transport import SPEC_MAX_BYTES, SpecError, SpecServer, fetch_spec
from deploy.runtime.spec import SpecMismatch, build_spec, check_spec, install_spec
from deploy.scenario.config import load_scenario
from deploy.scenario.team import build_map, build_team


def test_random_map_spec_rebuilds_the_same_team(tmp_path):
    sc = load_scenario("paper-ugv", ["seed=4"])
    spec = build_spec(sc, "r1")
    assert spec.files == ()
    again = install_spec(decode(encode(spec), max_bytes=SPEC_MAX_BYTES), tmp_path)
    assert again.seed == 4 and again.ugv == sc.ugv and again.radio == sc.radio
    a, b = build_team(sc), build_team(again)
    assert np.array_equal(a.occupancy, b.occupancy) and np.array_equal(a.ugv_starts, b.ugv_starts)


def test_map_file_travels_as_its_grid(tmp_path):
    sc = load_scenario("den312d", ["ticks=5"])
    spec = build_spec(sc, "r1")
    (f,) = spec.files
    assert f.key == "map.file" and f.name == "map.npy"
    again = install_spec(spec, tmp_path)
    assert again.map.file == str((tmp_path / "files" / "map.npy").resolve())
    assert np.array_equal(build_map(again), build_map(sc))


def test_damaged_spec_is_refused(tmp_path):
    spec = build_spec(load_scenario("den312d", ["ticks=5"]), "r1")
    (f,) = spec.files
    flipped = bytes([f.data[0] ^ 1]) + f.data[1:]
    with pytest.raises(SpecMismatch, match="sha256"):
        check_spec(dataclasses.replace(spec, files=(dataclasses.replace(f, data=flipped),)))
    forged = RunFile(f.key, f.name, hashlib.sha256(flipped).hexdigest(), flipped)
    with pytest.raises(SpecMismatch, match="digest"):
        check_spec(dataclasses.replace(spec, files=(forged,)))
    with pytest.raises(SpecMismatch, match="digest"):
        install_spec(dataclasses.replace(spec, scenario_json=spec.scenario_json + " "), tmp_path)


@pytest.mark.timeout(60)
def test_a_host_router_fetches_the_spec_through_the_worlds_router(tmp_path):
    world_ep = loopback_endpoint(free_port())
    spec = build_spec(load_scenario("paper-ugv"), "run-a")
    with open_router(world_ep) as world:
        server = SpecServer(world, Keys("run-a"), spec)
        try:
            with open_host_router(loopback_endpoint(free_port()), world_ep) as host:
                assert fetch_spec(host, 30) == spec
            with open_client(world_ep) as client:
                assert fetch_spec(client, 30).digest == spec.digest
            assert server.served == 2
        finally:
            server.close()


@pytest.mark.timeout(60)
def test_fetch_spec_gives_up_and_refuses_two_runs():
    world_ep = loopback_endpoint(free_port())
    with open_router(world_ep) as world, open_client(world_ep) as client:
        with pytest.raises(SpecError, match="no run answered within 0.5 s"):
            fetch_spec(client, 0.5)
        sc = load_scenario("paper-ugv")
        servers = [SpecServer(world, Keys(r), build_spec(sc, r)) for r in ("a", "b")]
        try:
            with pytest.raises(SpecError, match="several runs answered: a, b"):
                fetch_spec(client, 10)
        finally:
            for s in servers:
                s.close()
