"""What hides the peer: a floor map carved from the model's hits and misses along lines of sight
(pure).

Mocap says *that* the peer is in the camera's field of view, not that the camera can see it: a
box, a cylinder or a person standing between the two hides it, and the model then rightly sees
nothing. Such frames look exactly like a wrong pose to the projection audit. But what stands in
the room stays where it is, so the frames explain each other: every in-view frame draws lines of
sight on the floor from the camera to the peer, and where the model saw the peer those lines are
free, where it saw nothing something is on them. A floor cell that many lines of sight the model
missed cross, and none it saw, is an occluder (space carving, with the model as the sensor). A
frame whose own lines of sight run into such a cell is explained by it; a wrong pose is not,
unless other frames missed the peer along the same line.

A frame never explains itself: its score comes from the map without the frames of the same
camera in its neighbouring time blocks (`window_s`), so a mocap fault that lasts a few seconds
cannot mark its own line of sight. Everything is planar (the floor), from the index's mocap
positions and the model's per-frame belief that it sees the peer; no renderer truth.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pandas as pd

COLUMNS = ("cam_x", "cam_y", "peer_x", "peer_y", "camera", "peer", "t_ns", "visible")


@dataclass(frozen=True)
class OcclusionOptions:
    cell_m: float = 0.05  # floor grid cell [m]
    step_m: float = 0.02  # sampling step along a line of sight [m]
    near_camera_m: float = 0.1  # lines of sight start this far from the camera (its own body)
    # Lines of sight end this many peer radii before the peer's reference point (its own body),
    # and two more pass this many radii to either side of it: a partly hidden peer is often
    # hidden on one side only.
    stop_radii: float = 1.25
    lateral_radii: float = 0.7
    prior_seen: float = 2.0  # pseudo-count of free looks per cell: one miss is not an occluder
    min_misses: float = 1.0  # a cell needs this much missed-look weight to count at all
    window_s: float = 5.0  # a frame's score leaves out its camera's frames within ~this [s]
    # Blocked lines give their weight to their most occluder-like cells (`occlusion_scores`):
    # how sharply, and how many rounds.
    sharpness: float = 4.0
    iterations: int = 3


@dataclass(frozen=True)
class Grid:
    x0: float
    y0: float
    cell: float
    nx: int
    ny: int

    @property
    def size(self) -> int:
        return self.nx * self.ny

    def cells(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        ix = np.clip(((x - self.x0) / self.cell).astype(np.int64), 0, self.nx - 1)
        iy = np.clip(((y - self.y0) / self.cell).astype(np.int64), 0, self.ny - 1)
        return np.unique(ix * self.ny + iy)


def grid_for(xs: np.ndarray, ys: np.ndarray, cell: float, margin: float = 0.5) -> Grid:
    """A grid covering the given floor points with a margin."""
    x0, y0 = float(np.min(xs)) - margin, float(np.min(ys)) - margin
    nx = int((float(np.max(xs)) + margin - x0) / cell) + 1
    ny = int((float(np.max(ys)) + margin - y0) / cell) + 1
    return Grid(x0, y0, cell, nx, ny)


def sight_line(
    grid: Grid, start: np.ndarray, end: np.ndarray, near: float, stop: float, step: float
) -> np.ndarray:
    """Cell ids along the segment start -> end (2-vectors), from `near` after the start to `stop`
    before the end; empty when the two are closer than that."""
    d = end - start
    length = float(np.hypot(d[0], d[1]))
    t = np.arange(near, length - stop, step)
    if not len(t) or length == 0:
        return np.zeros(0, np.int64)
    e = d / length
    return grid.cells(start[0] + e[0] * t, start[1] + e[1] * t)


def occlusion_scores(
    index: pd.DataFrame,
    sees: np.ndarray,
    radius_m: Mapping[str, float],
    options: OcclusionOptions = OcclusionOptions(),
) -> np.ndarray | None:
    """Per index row, how strongly something the other frames ran into stands on its lines of
    sight, in [0, 1] (NaN where not judged); None when the index has no mocap positions.

    `sees` (per row) is the model's probability that it sees the peer (the projection audit's
    posterior; NaN where not judged). Only in-view rows with a finite `sees` and known positions
    draw lines and get a score. Each row draws three lines (`_lines`); a row adds `sees` as a
    free look to the cells of its centre line (a peer seen whole clears it; one seen only in
    part may still be hidden on a side) and `1 - sees` as a blocked look to the cells of all
    three. A cell's occluder score is `blocked / (blocked + free + prior_seen)`. A blocked line
    says that *some* cell on it is occupied, not every one, so its weight is then given again
    to its cells in proportion to how occluder-like each already is against the line's most
    occluder-like cell (to the power `sharpness`, `iterations` times): lines that run into a
    pillar stop marking the free floor they crossed on the way. A row's score is the largest
    over the cells of its lines, from the map without its camera's rows in its own and the
    neighbouring `window_s` blocks.
    """
    if not set(COLUMNS) <= set(index.columns):
        return None
    index = index.reset_index(drop=True)
    sees = np.asarray(sees, np.float64)
    xy = index[["cam_x", "cam_y", "peer_x", "peer_y"]].to_numpy(np.float64)
    radius = index["peer"].astype(str).map(dict(radius_m)).to_numpy(np.float64)
    use = (
        index["visible"].to_numpy(bool)
        & np.isfinite(sees)
        & np.isfinite(xy).all(axis=1)
        & (radius > 0)
    )
    scores = np.full(len(index), np.nan)
    rows = np.flatnonzero(use)
    if not len(rows):
        return scores
    grid = grid_for(xy[rows][:, [0, 2]].ravel(), xy[rows][:, [1, 3]].ravel(), options.cell_m)
    looks = _looks(grid, rows, xy, radius, sees, options)
    blocked_w = looks.blocked_weight(looks.cell_score(grid, options), options)
    for _ in range(options.iterations):
        occ = looks.occupancy(grid, blocked_w, None, options)
        blocked_w = looks.blocked_weight(occ, options)
    totals = looks.totals(grid, blocked_w)

    t_s = index["t_ns"].to_numpy(np.float64) / 1e9
    block = np.floor((t_s - t_s[rows].min()) / options.window_s).astype(np.int64)
    camera = index["camera"].astype(str).to_numpy()
    for cam in np.unique(camera[rows]):
        mine = rows[camera[rows] == cam]
        for b in np.unique(block[mine]):
            nearby = mine[np.abs(block[mine] - b) <= 1]
            occ = looks.occupancy(grid, blocked_w, nearby, options, totals)
            for r in mine[block[mine] == b]:
                scores[r] = looks.row_score(int(r), occ)
    return scores


@dataclass
class _Looks:
    """Every row's lines of sight as (line, cell) pairs, for vectorized sums over the floor."""

    pair_line: np.ndarray  # per pair: its line
    pair_cell: np.ndarray  # per pair: its cell
    line_row: np.ndarray  # per line: its index row
    line_blocked: np.ndarray  # per line: 1 - sees of its row
    line_free: np.ndarray  # per line: sees of its row on centre lines, 0 on side lines
    row_pairs: dict[int, np.ndarray]  # per row: its pairs

    def _sum(self, grid: Grid, weight: np.ndarray, pairs: np.ndarray | None) -> np.ndarray:
        cells = self.pair_cell if pairs is None else self.pair_cell[pairs]
        return np.bincount(cells, weight, minlength=grid.size)

    def _pairs_of(self, rows: np.ndarray | None) -> np.ndarray | None:
        if rows is None:
            return None
        return np.concatenate([self.row_pairs[int(r)] for r in rows] or [np.zeros(0, np.int64)])

    def cell_score(self, grid: Grid, options: OcclusionOptions) -> np.ndarray:
        """The plain count-based occluder score per cell (every blocked line marks every cell)."""
        return self.occupancy(grid, self.line_blocked[self.pair_line], None, options)

    def totals(self, grid: Grid, blocked_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per cell, the blocked and the free weight of every pair."""
        return self._sum(grid, blocked_w, None), self._sum(
            grid, self.line_free[self.pair_line], None
        )

    def occupancy(
        self,
        grid: Grid,
        blocked_w: np.ndarray,
        left_out: np.ndarray | None,
        options: OcclusionOptions,
        totals: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> np.ndarray:
        """Per cell, blocked / (blocked + free + prior) from the per-pair blocked weights, without
        the pairs of the rows `left_out` (`totals`: `self.totals(grid, blocked_w)`, if known)."""
        blocked, free = totals if totals is not None else self.totals(grid, blocked_w)
        out = self._pairs_of(left_out)
        if out is not None and len(out):
            free_w = self.line_free[self.pair_line[out]]
            blocked = np.clip(blocked - self._sum(grid, blocked_w[out], out), 0, None)
            free = np.clip(free - self._sum(grid, free_w, out), 0, None)
        return np.where(
            blocked >= options.min_misses, blocked / (blocked + free + options.prior_seen), 0.0
        )

    def blocked_weight(self, occ: np.ndarray, options: OcclusionOptions) -> np.ndarray:
        """Per pair, its line's blocked weight shared out by how occluder-like the cell is
        against the line's most occluder-like one."""
        at = occ[self.pair_cell]
        top = np.zeros(len(self.line_row))
        np.maximum.at(top, self.pair_line, at)
        ratio = np.divide(
            at, top[self.pair_line], out=np.zeros_like(at), where=top[self.pair_line] > 0
        )
        return self.line_blocked[self.pair_line] * ratio**options.sharpness

    def row_score(self, row: int, occ: np.ndarray) -> float:
        pairs = self.row_pairs[row]
        return float(occ[self.pair_cell[pairs]].max()) if len(pairs) else 0.0


def _looks(
    grid: Grid,
    rows: np.ndarray,
    xy: np.ndarray,
    radius: np.ndarray,
    sees: np.ndarray,
    options: OcclusionOptions,
) -> _Looks:
    pair_line, pair_cell, line_row, centre = [], [], [], []
    row_pairs: dict[int, np.ndarray] = {}
    n_pairs = 0
    for r in rows:
        start = n_pairs
        for k, cells in enumerate(_lines(grid, xy[r], float(radius[r]), options)):
            pair_line.append(np.full(len(cells), len(line_row)))
            pair_cell.append(cells)
            line_row.append(int(r))
            centre.append(k == 0)
            n_pairs += len(cells)
        row_pairs[int(r)] = np.arange(start, n_pairs)
    lr = np.array(line_row)
    is_centre = np.array(centre)
    return _Looks(
        pair_line=np.concatenate(pair_line).astype(np.int64),
        pair_cell=np.concatenate(pair_cell).astype(np.int64),
        line_row=lr,
        line_blocked=1.0 - sees[lr],
        line_free=np.where(is_centre, sees[lr], 0.0),
        row_pairs=row_pairs,
    )


def _lines(
    grid: Grid, xy: np.ndarray, radius: float, options: OcclusionOptions
) -> list[np.ndarray]:
    """The cells of a row's centre line of sight and of its two side lines."""
    camera, peer = xy[:2], xy[2:]
    d = peer - camera
    length = float(np.hypot(d[0], d[1]))
    normal = np.array([-d[1], d[0]]) / length if length > 0 else np.zeros(2)
    side = options.lateral_radii * radius
    stop = options.stop_radii * radius
    return [
        sight_line(grid, camera, peer + k * side * normal, options.near_camera_m, stop,
                   options.step_m)
        for k in (0.0, -1.0, 1.0)
    ]  # fmt: skip
