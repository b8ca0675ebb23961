"""The World: the truth of a run (robot positions, latency, the tick) advanced one tick at a time.

Pure and seeded by its inputs: no I/O and no clocks. A tick applies every UGV's unit moves and the
UAV's move, then updates latency from where the UGVs now stand. Tick 0 is the start: latency is
`initial` except the cells the UGVs see from their starting cells, which are 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from world.fov import in_fov, uav_step
from world.grid import DELTAS, MOVE_NAMES, apply_move
from world.latency import LatencyField, LatencyParams
from world.sight import Sight
from world.visibility import VisibilityTable


@dataclass(frozen=True)
class WorldParams:
    vis_range: float = 5.0
    ugv_speed: int = 1
    uav_speed: int = 6
    uav_fov: int = 30
    latency: LatencyParams = field(default_factory=LatencyParams)


@dataclass(frozen=True)
class TickResult:
    tick: int
    avg_latency: float
    detections: dict[int, tuple[int, int]]  # UGVs inside the UAV's FOV, by index
    blocked_moves: int  # unit moves refused this tick (into a blocked cell or off the map)


class World:
    """True state of one run. `table` is the visibility table of the map at `params.vis_range`."""

    def __init__(
        self,
        table: VisibilityTable,
        params: WorldParams,
        ugv_starts: np.ndarray,
        uav_start: tuple[int, int] | None = None,
        sight: Sight | None = None,
    ) -> None:
        """`sight`: the table's Sight, if it was built already (it is read only)."""
        if table.radius != float(params.vis_range):
            raise ValueError(f"table radius {table.radius} != vis_range {params.vis_range}")
        self.table = table
        self.params = params
        self.occupancy = table.occupancy
        starts = np.asarray(ugv_starts, dtype=np.int64).reshape(-1, 2)
        table.linear(starts)  # checks every start is a free cell of the map
        self.ugv_positions = starts.copy()
        self.uav_position = None if uav_start is None else (int(uav_start[0]), int(uav_start[1]))
        if self.uav_position is not None:
            r, c = self.uav_position
            if not (0 <= r < self.occupancy.shape[0] and 0 <= c < self.occupancy.shape[1]):
                raise ValueError(f"UAV start {self.uav_position} is outside the map")
        self.latency = LatencyField(table, params.latency, sight)
        self.latency.observe(self.ugv_positions)
        self.tick = 0
        self.blocked_moves = 0

    @property
    def n_ugvs(self) -> int:
        return len(self.ugv_positions)

    def detections(self) -> dict[int, tuple[int, int]]:
        """The UGVs inside the UAV's square FOV now (none without a UAV)."""
        if self.uav_position is None or self.n_ugvs == 0:
            return {}
        seen = in_fov(self.ugv_positions, self.uav_position, self.params.uav_fov)
        return {int(i): tuple(int(v) for v in self.ugv_positions[i]) for i in np.flatnonzero(seen)}

    def step(self, ugv_moves, uav_move: int | None = None) -> TickResult:
        """Advance one tick. `ugv_moves[i]` is UGV i's sequence of at most `ugv_speed` unit moves
        (an int is one move); `uav_move` is the UAV's direction (0 hovers)."""
        if len(ugv_moves) != self.n_ugvs:
            raise ValueError(f"expected moves for {self.n_ugvs} UGVs, got {len(ugv_moves)}")
        blocked = 0
        for i, moves in enumerate(ugv_moves):
            moves = [moves] if isinstance(moves, int | np.integer) else list(moves)
            if len(moves) > self.params.ugv_speed:
                raise ValueError(
                    f"UGV {i}: {len(moves)} moves exceed speed {self.params.ugv_speed}"
                )
            pos = (int(self.ugv_positions[i, 0]), int(self.ugv_positions[i, 1]))
            for move in moves:
                _check_move(move)
                new = apply_move(self.occupancy, pos, int(move))
                blocked += new == pos and int(move) != 0
                pos = new
            self.ugv_positions[i] = pos
        if self.uav_position is not None and uav_move is not None:
            _check_move(uav_move)
            self.uav_position = uav_step(
                self.uav_position, int(uav_move), self.params.uav_speed, self.occupancy.shape
            )
        self.latency.tick(self.ugv_positions)
        self.tick += 1
        self.blocked_moves += blocked
        return TickResult(self.tick, self.latency.average(), self.detections(), blocked)


def _check_move(move) -> None:
    if not isinstance(move, int | np.integer) or not 0 <= int(move) < len(DELTAS):
        raise ValueError(
            f"a move is an int in 0..{len(DELTAS) - 1} ({', '.join(MOVE_NAMES)}), got {move!r}"
        )
