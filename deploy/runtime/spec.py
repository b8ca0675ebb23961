"""What the world hands every host: the validated scenario and the files it names, by value.

A host is given only the world's endpoint. It asks for the run's RunSpec (comms.transport.fetch_spec)
and rebuilds the scenario from it here, so hosts share no filesystem with the world and cannot
disagree with it about the map, the planners or the seed. A map file is shipped as its occupancy
grid (`.npy`), whatever format it was read from: a ROS `.yaml` names a second file, and the grid is
what every process builds anyway. A UAV policy checkpoint is shipped as its bytes.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np

from comms.messages import RunFile, RunSpec
from deploy.scenario.config import Scenario, resolve_path, scenario_from_dict, scenario_to_dict
from deploy.scenario.ground import build_map

FILES_DIR = "files"  # under a host's run folder


class SpecMismatch(ValueError):
    """A spec whose content does not match its digests (damaged, or not what the world sent)."""


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def spec_digest(scenario_json: str, files: tuple[RunFile, ...]) -> str:
    """One digest over the scenario text and every file's key, name and content digest."""
    h = hashlib.sha256(scenario_json.encode())
    for f in files:
        h.update(f"\0{f.key}\0{f.name}\0{f.sha256}".encode())
    return h.hexdigest()


def build_spec(sc: Scenario, run: str, instance: str = "") -> RunSpec:
    """The spec of run `run` of scenario `sc` (raises MapError/OSError for a file it cannot read)."""
    files = []
    if sc.map.file is not None:
        buf = io.BytesIO()
        np.save(buf, build_map(sc), allow_pickle=False)
        data = buf.getvalue()
        files.append(RunFile("map.file", "map.npy", _sha256(data), data))
    if sc.uav.enabled and sc.uav.checkpoint is not None:
        path = resolve_path(sc, sc.uav.checkpoint)
        data = path.read_bytes()
        files.append(RunFile("uav.checkpoint", path.name, _sha256(data), data))
    text = json.dumps(scenario_to_dict(sc), sort_keys=True)
    files = tuple(files)
    return RunSpec(run, text, files, spec_digest(text, files), instance)


def check_spec(spec: RunSpec) -> None:
    """Raise SpecMismatch unless every file and the whole spec match their digests."""
    for f in spec.files:
        if _sha256(f.data) != f.sha256:
            raise SpecMismatch(f"file {f.name} ({f.key}) does not match its sha256")
    if spec_digest(spec.scenario_json, spec.files) != spec.digest:
        raise SpecMismatch("the spec does not match its digest")


def install_spec(spec: RunSpec, out_dir: Path, write: bool = True) -> Scenario:
    """Check the spec, write its files under out_dir/files/, and return the scenario pointing at
    them (`write=False`: an earlier call wrote them there already). Raises SpecMismatch, or
    ScenarioError if this host's schema rejects the scenario."""
    check_spec(spec)
    data = json.loads(spec.scenario_json)
    where = Path(out_dir) / FILES_DIR
    if write:
        where.mkdir(parents=True, exist_ok=True)
    for f in spec.files:
        section, _, key = f.key.partition(".")
        if f.key not in ("map.file", "uav.checkpoint"):
            raise SpecMismatch(f"file {f.name} stands for an unknown key {f.key!r}")
        path = where / f.name
        if write:
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_bytes(f.data)
            tmp.replace(path)
        data[section][key] = str(path.resolve())
    return scenario_from_dict(data, None)
