"""The Racer's circuit: centreline geometry, track coordinates and precomputed range finders.

The circuit is a closed centripetal Catmull-Rom spline through `CONTROL_POINTS` (metres, world
frame: x east, y south, as on screen), resampled every `SAMPLE_SPACING_M` metres of arc length,
`HALF_WIDTH_M` wide on each side of the centreline. It runs clockwise, 1,277 m long: a start
straight, then eleven distinct turns (eight right, three left; radii 18–67 m at their apexes, the
tightest point 13 m), among them a hairpin, an S-bend and a long right-hander onto the straight.

Everything a step needs is precomputed once per process (`load_track()`, cached):

- `nearest_index`: a 1 m grid over the world holding the nearest centreline sample, so that the
  track coordinates (arc length `s`, signed lateral offset `d`, positive to the right of the
  direction of travel) of any point cost two gathers and a projection instead of a search.
- `range_table`: the distance from a point on the track to the track edge along a ray, tabulated
  over arc length (`RANGE_ARC_STEP_M`), lateral offset (`RANGE_LATERAL_STEP_M`) and ray angle
  relative to the track axis (`RANGE_ANGLE_BINS` bins over the full turn), found once by
  sphere tracing the distance field `HALF_WIDTH_M - |p - centreline|`. A step reads the 19
  range finders by trilinear interpolation in this table instead of marching rays or
  intersecting them with edge segments.

No library tabulates ray lengths in track coordinates, so this is written here by hand; the
nearest-sample search uses scipy's cKDTree.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

CONTROL_POINTS_M = 1.5 * np.array(
    [
        (160, 25),
        (250, 30),
        (300, 55),
        (312, 105),
        (288, 138),
        (240, 132),
        (205, 158),
        (212, 198),
        (180, 225),
        (120, 215),
        (100, 175),
        (55, 182),
        (25, 140),
        (30, 70),
        (60, 30),
    ],
    dtype=np.float64,
)
"""Where the centreline passes, in driving order; the start line is at the first point, in the
middle of the start straight."""

HALF_WIDTH_M = 6.0
SAMPLE_SPACING_M = 0.5
WORLD_MARGIN_M = 60.0
"""Grass around the circuit's bounding box; the car cannot leave the world rectangle."""
GRID_CELL_M = 1.0
RANGE_MAX_M = 200.0
"""Range of the track-edge and obstacle sensors, as in TORCS."""
RANGE_ARC_STEP_M = 1.0
RANGE_LATERAL_STEP_M = 1.0
RANGE_ANGLE_BINS = 144
TRACE_CELL_M = 0.25


@dataclass(frozen=True, eq=False)
class Track:
    """The circuit's precomputed geometry (see the module docstring)."""

    centre: np.ndarray  # (M, 2) centreline samples, SAMPLE_SPACING_M apart
    tangent: np.ndarray  # (M, 2) unit direction of travel
    normal: np.ndarray  # (M, 2) unit normal pointing to the right of travel
    heading: np.ndarray  # (M,) angle of the tangent, radians (clockwise on screen)
    curvature: np.ndarray  # (M,) signed curvature 1/m, positive for a right-hand turn
    length: float
    world_min: np.ndarray  # (2,) top-left corner of the world rectangle, metres
    world_size: np.ndarray  # (2,) width and height of the world, metres
    nearest_index: np.ndarray  # (H, W) int32 nearest centreline sample per grid cell
    range_table: np.ndarray  # (S, D, A) float32 distance to the edge, metres

    @property
    def samples(self) -> int:
        return len(self.centre)

    def project(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Track coordinates of world points: (arc length s in [0, L), lateral d, sample index)."""
        height, width = self.nearest_index.shape
        column = np.clip(((x - self.world_min[0]) / GRID_CELL_M).astype(np.int64), 0, width - 1)
        row = np.clip(((y - self.world_min[1]) / GRID_CELL_M).astype(np.int64), 0, height - 1)
        index = self.nearest_index[row, column]
        # The grid's sample is up to a cell away; one projection on its tangent refines it.
        along = (x - self.centre[index, 0]) * self.tangent[index, 0] + (
            y - self.centre[index, 1]
        ) * self.tangent[index, 1]
        index = (index + np.rint(along / SAMPLE_SPACING_M).astype(np.int64)) % self.samples
        offset_x = x - self.centre[index, 0]
        offset_y = y - self.centre[index, 1]
        along = offset_x * self.tangent[index, 0] + offset_y * self.tangent[index, 1]
        lateral = offset_x * self.normal[index, 0] + offset_y * self.normal[index, 1]
        arc = np.mod(index * SAMPLE_SPACING_M + along, self.length)
        return arc, lateral, index

    def edge_ranges(
        self, arc: np.ndarray, lateral: np.ndarray, ray_angles: np.ndarray
    ) -> np.ndarray:
        """Distance (m) to the track edge along rays from on-track points.

        `arc`, `lateral` have shape (N,); `ray_angles` (N, R) are relative to the track axis,
        radians, positive clockwise. Points must be on the track (|lateral| <= HALF_WIDTH_M).
        """
        arcs, laterals, angles = self.range_table.shape
        # float32 and int32 halve the memory traffic of the 8 gathers per ray.
        arc_position = (arc / RANGE_ARC_STEP_M).astype(np.float32)[:, None]
        lateral_position = np.clip(
            (lateral + HALF_WIDTH_M) / RANGE_LATERAL_STEP_M, 0.0, laterals - 1.0001
        ).astype(np.float32)[:, None]
        angle_position = (np.mod(ray_angles, 2 * np.pi) * (angles / (2 * np.pi))).astype(np.float32)
        a0 = arc_position.astype(np.int32)
        l0 = lateral_position.astype(np.int32)
        g0 = angle_position.astype(np.int32)
        fa = arc_position - a0
        fl = lateral_position - l0
        fg = angle_position - g0
        a1 = (a0 + 1) % arcs
        a0 %= arcs
        g0 %= angles
        g1 = (g0 + 1) % angles
        table = self.range_table.reshape(-1)
        stride_arc = laterals * angles

        def corner(arc_index: np.ndarray, lateral_index: np.ndarray) -> np.ndarray:
            base = arc_index * stride_arc + lateral_index * angles
            low = table[base + g0]
            return low + fg * (table[base + g1] - low)

        near_left, near_right = corner(a0, l0), corner(a0, l0 + 1)
        far_left, far_right = corner(a1, l0), corner(a1, l0 + 1)
        near = near_left + fl * (near_right - near_left)
        far = far_left + fl * (far_right - far_left)
        return near + fa * (far - near)

    def distance_field(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Signed distance (m) to the track edge: positive on the track, negative off it."""
        _, lateral, _ = self.project(x, y)
        return HALF_WIDTH_M - np.abs(lateral)


def _catmull_rom_closed(points: np.ndarray, per_segment: int = 400) -> np.ndarray:
    """Dense points on the closed centripetal Catmull-Rom spline through `points`."""
    padded = np.concatenate([points[-1:], points, points[:2]])
    pieces = []
    for i in range(1, len(points) + 1):
        p0, p1, p2, p3 = padded[i - 1 : i + 3]
        t0 = 0.0
        t1 = t0 + np.linalg.norm(p1 - p0) ** 0.5
        t2 = t1 + np.linalg.norm(p2 - p1) ** 0.5
        t3 = t2 + np.linalg.norm(p3 - p2) ** 0.5
        t = np.linspace(t1, t2, per_segment, endpoint=False)[:, None]
        a1 = (t1 - t) / (t1 - t0) * p0 + (t - t0) / (t1 - t0) * p1
        a2 = (t2 - t) / (t2 - t1) * p1 + (t - t1) / (t2 - t1) * p2
        a3 = (t3 - t) / (t3 - t2) * p2 + (t - t2) / (t3 - t2) * p3
        b1 = (t2 - t) / (t2 - t0) * a1 + (t - t0) / (t2 - t0) * a2
        b2 = (t3 - t) / (t3 - t1) * a2 + (t - t1) / (t3 - t1) * a3
        pieces.append((t2 - t) / (t2 - t1) * b1 + (t - t1) / (t2 - t1) * b2)
    return np.concatenate(pieces)


def _resample(dense: np.ndarray) -> tuple[np.ndarray, float]:
    closed = np.concatenate([dense, dense[:1]])
    cumulative = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    length = float(cumulative[-1])
    # A whole number of range-table rows, so that both tables wrap at the same arc length.
    samples = int(round(length / RANGE_ARC_STEP_M)) * int(RANGE_ARC_STEP_M / SAMPLE_SPACING_M)
    arc = np.arange(samples) * (length / samples)
    centre = np.stack(
        [np.interp(arc, cumulative, closed[:, 0]), np.interp(arc, cumulative, closed[:, 1])], 1
    )
    # The samples are then treated as SAMPLE_SPACING_M apart (a stretch of under 0.05 %), so that
    # sample index times spacing is arc length.
    return centre, samples * SAMPLE_SPACING_M


def _clearance_grid(track: Track) -> np.ndarray:
    """The distance field sampled every TRACE_CELL_M metres, shape (rows, columns).

    Only cells near the track are computed; the rest hold -HALF_WIDTH_M, since a ray stops at
    the first off-track cell whatever its value."""
    columns, rows = np.ceil(track.world_size / TRACE_CELL_M).astype(int)
    coarse_rows, coarse_columns = track.nearest_index.shape
    coarse_x = track.world_min[0] + (np.arange(coarse_columns) + 0.5) * GRID_CELL_M
    coarse_y = track.world_min[1] + (np.arange(coarse_rows) + 0.5) * GRID_CELL_M
    nearest = track.centre[track.nearest_index]
    coarse_distance = np.hypot(
        coarse_x[None, :] - nearest[..., 0], coarse_y[:, None] - nearest[..., 1]
    )
    near_coarse = coarse_distance < HALF_WIDTH_M + GRID_CELL_M
    per_cell = int(round(GRID_CELL_M / TRACE_CELL_M))
    near = np.repeat(np.repeat(near_coarse, per_cell, axis=0), per_cell, axis=1)[:rows, :columns]
    fine_row, fine_column = np.nonzero(near)
    clearance = np.full((rows, columns), -HALF_WIDTH_M, np.float32)
    clearance[fine_row, fine_column] = track.distance_field(
        track.world_min[0] + (fine_column + 0.5) * TRACE_CELL_M,
        track.world_min[1] + (fine_row + 0.5) * TRACE_CELL_M,
    )
    return clearance


def _sphere_trace(
    track: Track, clearance_grid: np.ndarray, start: np.ndarray, direction: np.ndarray
) -> np.ndarray:
    """Distance from on-track points `start` (K, 2) along unit `direction` (K, 2) to the edge."""
    rows, columns = clearance_grid.shape
    clearance_cells = clearance_grid.reshape(-1)
    cell = TRACE_CELL_M
    minimum_step = 0.1
    # The first step is taken blind so that rays starting on an edge and pointing inwards go on.
    travelled = np.full(len(start), minimum_step)
    active = np.arange(len(start))
    origin_x = (start[:, 0] - track.world_min[0]) / cell
    origin_y = (start[:, 1] - track.world_min[1]) / cell
    step_x = direction[:, 0] / cell
    step_y = direction[:, 1] / cell
    while active.size:
        distance = travelled[active]
        column = np.clip(
            (origin_x[active] + distance * step_x[active]).astype(np.int64), 0, columns - 1
        )
        row = np.clip((origin_y[active] + distance * step_y[active]).astype(np.int64), 0, rows - 1)
        clearance = clearance_cells[row * columns + column]
        done = (clearance < minimum_step) | (distance >= RANGE_MAX_M)
        travelled[active] = distance + np.maximum(clearance, minimum_step)
        travelled[active[done]] = distance[done]
        active = active[~done]
    return np.minimum(travelled, RANGE_MAX_M)


def _range_table(track: Track) -> np.ndarray:
    arc_rows = int(round(track.length / RANGE_ARC_STEP_M))
    lateral_values = np.arange(-HALF_WIDTH_M, HALF_WIDTH_M + 1e-9, RANGE_LATERAL_STEP_M)
    angle_values = np.arange(RANGE_ANGLE_BINS) * (2 * np.pi / RANGE_ANGLE_BINS)
    table = np.empty((arc_rows, len(lateral_values), RANGE_ANGLE_BINS), dtype=np.float32)
    clearance_grid = _clearance_grid(track)
    rows_per_chunk = 64
    for first_row in range(0, arc_rows, rows_per_chunk):
        rows = np.arange(first_row, min(first_row + rows_per_chunk, arc_rows))
        index = (rows * RANGE_ARC_STEP_M / SAMPLE_SPACING_M).astype(np.int64)
        origin = (
            track.centre[index, None, :]
            + lateral_values[None, :, None] * track.normal[index, None, :]
        )
        ray_heading = track.heading[index, None] + angle_values[None, :]
        shape = (len(rows), len(lateral_values), RANGE_ANGLE_BINS, 2)
        start = np.broadcast_to(origin[:, :, None, :], shape).reshape(-1, 2)
        unit = np.stack([np.cos(ray_heading), np.sin(ray_heading)], axis=-1)
        direction = np.broadcast_to(unit[:, None, :, :], shape).reshape(-1, 2)
        table[rows] = _sphere_trace(track, clearance_grid, start, direction).reshape(shape[:3])
    return table


@functools.cache
def load_track() -> Track:
    """Build (once per process) the circuit and its lookup tables: 1–2 s of NumPy work."""
    centre, length = _resample(_catmull_rom_closed(CONTROL_POINTS_M))
    ahead = np.roll(centre, -1, axis=0)
    behind = np.roll(centre, 1, axis=0)
    first = (ahead - behind) / (2 * SAMPLE_SPACING_M)
    second = (ahead - 2 * centre + behind) / SAMPLE_SPACING_M**2
    speed = np.linalg.norm(first, axis=1)
    tangent = first / speed[:, None]
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    heading = np.arctan2(tangent[:, 1], tangent[:, 0])
    curvature = (first[:, 0] * second[:, 1] - first[:, 1] * second[:, 0]) / speed**3

    world_min = centre.min(axis=0) - WORLD_MARGIN_M
    world_size = centre.max(axis=0) + WORLD_MARGIN_M - world_min
    columns, rows = np.ceil(world_size / GRID_CELL_M).astype(int)
    cell_x = world_min[0] + (np.arange(columns) + 0.5) * GRID_CELL_M
    cell_y = world_min[1] + (np.arange(rows) + 0.5) * GRID_CELL_M
    grid_x, grid_y = np.meshgrid(cell_x, cell_y)
    _, nearest = cKDTree(centre).query(np.stack([grid_x.ravel(), grid_y.ravel()], axis=1))
    nearest_index = nearest.reshape(rows, columns).astype(np.int32)

    track = Track(
        centre=centre,
        tangent=tangent,
        normal=normal,
        heading=heading,
        curvature=curvature,
        length=length,
        world_min=world_min,
        world_size=world_size,
        nearest_index=nearest_index,
        range_table=np.empty((0, 0, 0), dtype=np.float32),
    )
    return dataclasses.replace(track, range_table=_range_table(track))
