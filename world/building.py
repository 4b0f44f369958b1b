"""Built-in maps: the paper's office-like building and seeded procedural buildings.

All maps here are fully known: every cell is FREE or OCCUPIED, and every free
cell is 4-connected to the map's ``start_m``. Walls are
``max(1 m, 2 cells)`` thick so that a range sensor traced cell by cell cannot
see through them.

- :func:`paper_map`: 100 m x 100 m, a central vertical corridor with three
  rooms on each side, each room with one door onto the corridor.
- :func:`procedural_building`: rooms made by recursive subdivision of a
  rectangle, one door in every dividing wall, optionally a main corridor.
- :func:`builtin_map`: either of the above by name (``"paper"``,
  ``"procedural:<seed>"``, or ``"procedural:<seed>:<width>x<height>"`` with its size in metres).
- :func:`start_poses`: a compact, deterministic block of distinct free start
  points for a fleet, around the map's start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from protocol.errors import ConfigError, MapError
from protocol.grid import FREE, OCCUPIED, GridGeometry
from world.grid import OccupancyGrid

__all__ = [
    "PAPER_SIZE_M",
    "builtin_map",
    "paper_map",
    "procedural_building",
    "start_poses",
    "spread_poses",
    "wall_thickness_cells",
]

#: Side of the paper map [m].
PAPER_SIZE_M = 100.0
#: Nominal wall thickness [m]; never less than 2 cells.
WALL_THICKNESS_M = 1.0
#: Coarsest resolution the built-in layouts still fit at [m].
MAX_RESOLUTION_M = 2.0


def wall_thickness_cells(resolution_m: float) -> int:
    """Wall thickness in cells: ``max(1 m, 2 cells)`` rounded up to whole cells."""
    return max(2, math.ceil(WALL_THICKNESS_M / resolution_m - 1e-9))


def _check_resolution(resolution_m: float) -> float:
    try:
        resolution_m = float(resolution_m)
    except (TypeError, ValueError):
        raise ConfigError(f"must be a number, got {resolution_m!r}", "resolution_m") from None
    if not (math.isfinite(resolution_m) and 0 < resolution_m <= MAX_RESOLUTION_M):
        raise ConfigError(
            f"must be a finite number in (0, {MAX_RESOLUTION_M}] m, got {resolution_m!r}", "resolution_m"
        )
    return resolution_m


def _cells(length_m: float, resolution_m: float) -> int:
    """A length [m] in whole cells (rounded to nearest)."""
    return int(round(length_m / resolution_m))


# -- the paper's map ------------------------------------------------------------


def paper_map(resolution_m: float = 0.5) -> OccupancyGrid:
    """The 100 m x 100 m building of the paper, named ``"paper"``.

    The grid has ``round(100 m / resolution_m)`` cells a side.

    Layout (metres, origin at the lower-left corner): an outer wall; a
    vertical corridor between walls at x = 44 m and x = 56 m (free about
    x in [45, 55] for 1 m walls) running from the bottom to the top wall;
    three rooms on each side (bottom, middle, top, about 43 m x 32 m each)
    separated by walls at y = 100/3 m and 200/3 m; each room has a single
    3 m door in the corridor wall at the room's vertical middle. ``start_m``
    is at the bottom of the corridor, (50, 3) m.
    """
    res = _check_resolution(resolution_m)
    n = _cells(PAPER_SIZE_M, res)
    t = wall_thickness_cells(res)
    cells = np.full((n, n), FREE, dtype=np.int8)

    # Outer wall.
    cells[:t, :] = OCCUPIED
    cells[-t:, :] = OCCUPIED
    cells[:, :t] = OCCUPIED
    cells[:, -t:] = OCCUPIED

    # Corridor walls: [44 m, 44 m + t) and [56 m - t, 56 m).
    left_wall = slice(_cells(44.0, res), _cells(44.0, res) + t)
    right_wall = slice(_cells(56.0, res) - t, _cells(56.0, res))
    cells[:, left_wall] = OCCUPIED
    cells[:, right_wall] = OCCUPIED

    # Walls between the rooms, on both sides of the corridor only.
    splits = [_cells(PAPER_SIZE_M * k / 3.0, res) - t // 2 for k in (1, 2)]
    for row in splits:
        cells[row : row + t, : left_wall.stop] = OCCUPIED
        cells[row : row + t, right_wall.start :] = OCCUPIED

    # One door per room, at the room's vertical middle.
    door = max(2, _cells(3.0, res))
    room_rows = [(t, splits[0]), (splits[0] + t, splits[1]), (splits[1] + t, n - t)]
    for lo, hi in room_rows:
        first = (lo + hi) // 2 - door // 2
        cells[first : first + door, left_wall] = FREE
        cells[first : first + door, right_wall] = FREE

    start_m = (PAPER_SIZE_M / 2.0, max(3.0, (t + 0.5) * res))
    geometry = GridGeometry(res, (0.0, 0.0), cells.shape)
    return OccupancyGrid(geometry, cells, start_m=start_m, name="paper")


# -- procedural buildings ----------------------------------------------------------


@dataclass
class _Room:
    """A free rectangle ``[x0, x1) x [y0, y1)`` in cells and the doors in the walls around it.

    ``left_doors`` / ``right_doors`` are row intervals ``[a, b)`` of doors in
    its left / right wall, ``bottom_doors`` / ``top_doors`` column intervals
    in its bottom / top wall. A new dividing wall must not block any of them.
    """

    x0: int
    x1: int
    y0: int
    y1: int
    left_doors: list[tuple[int, int]] = field(default_factory=list)
    right_doors: list[tuple[int, int]] = field(default_factory=list)
    bottom_doors: list[tuple[int, int]] = field(default_factory=list)
    top_doors: list[tuple[int, int]] = field(default_factory=list)


def _allowed_wall_starts(lo: int, hi: int, t: int, min_room: int, doors: list[tuple[int, int]]) -> np.ndarray:
    """Positions ``s`` for a wall ``[s, s + t)`` splitting ``[lo, hi)`` into two rooms of at
    least ``min_room`` cells and staying at least one cell clear of every door ``[a, b)``."""
    starts = np.arange(lo + min_room, hi - min_room - t + 1)
    for a, b in doors:
        starts = starts[(starts + t <= a - 1) | (starts >= b + 1)]
    return starts


def _subdivide(
    cells: np.ndarray,
    room: _Room,
    rng: np.random.Generator,
    t: int,
    min_room: int,
    max_room: int,
    door_cells: tuple[int, int],
    leaves: list[_Room],
) -> None:
    """Split ``room`` recursively by walls ``t`` cells thick, each with one door; collect the rooms.

    Every wall gets a door and no later wall crosses a door, so the rooms form a
    tree of doors: all of them stay connected.
    """
    width, height = room.x1 - room.x0, room.y1 - room.y0
    vertical = _allowed_wall_starts(room.x0, room.x1, t, min_room, room.bottom_doors + room.top_doors)
    horizontal = _allowed_wall_starts(room.y0, room.y1, t, min_room, room.left_doors + room.right_doors)
    if not len(vertical) and not len(horizontal):
        leaves.append(room)
        return
    # Big rooms are always split; rooms of a sensible size stop at random, so sizes vary.
    if max(width, height) <= max_room and rng.random() < 0.35:
        leaves.append(room)
        return
    if len(vertical) and len(horizontal):
        split_vertical = bool(rng.random() < (0.75 if width >= height else 0.25))
    else:
        split_vertical = bool(len(vertical))
    door = int(rng.integers(door_cells[0], door_cells[1] + 1))

    if split_vertical:
        s = int(rng.choice(vertical))
        door = min(door, height)
        a = int(rng.integers(room.y0, room.y1 - door + 1))
        cells[room.y0 : room.y1, s : s + t] = OCCUPIED
        cells[a : a + door, s : s + t] = FREE
        new_door = [(a, a + door)]
        children = (
            _Room(room.x0, s, room.y0, room.y1, room.left_doors, new_door,
                  [d for d in room.bottom_doors if d[1] <= s], [d for d in room.top_doors if d[1] <= s]),
            _Room(s + t, room.x1, room.y0, room.y1, new_door, room.right_doors,
                  [d for d in room.bottom_doors if d[0] >= s + t], [d for d in room.top_doors if d[0] >= s + t]),
        )  # fmt: skip
    else:
        s = int(rng.choice(horizontal))
        door = min(door, width)
        a = int(rng.integers(room.x0, room.x1 - door + 1))
        cells[s : s + t, room.x0 : room.x1] = OCCUPIED
        cells[s : s + t, a : a + door] = FREE
        new_door = [(a, a + door)]
        children = (
            _Room(room.x0, room.x1, room.y0, s,
                  [d for d in room.left_doors if d[1] <= s], [d for d in room.right_doors if d[1] <= s],
                  room.bottom_doors, new_door),
            _Room(room.x0, room.x1, s + t, room.y1,
                  [d for d in room.left_doors if d[0] >= s + t], [d for d in room.right_doors if d[0] >= s + t],
                  new_door, room.top_doors),
        )  # fmt: skip
    for child in children:
        _subdivide(cells, child, rng, t, min_room, max_room, door_cells, leaves)


def _door_onto_corridor(
    cells: np.ndarray,
    part: _Room,
    room: _Room,
    facing: str,
    t: int,
    door_cells: tuple[int, int],
    rng: np.random.Generator,
) -> None:
    """If ``room`` lies along ``part``'s ``facing`` edge (the corridor side), open a door there."""
    touches = {
        "top": room.y1 == part.y1,
        "bottom": room.y0 == part.y0,
        "right": room.x1 == part.x1,
        "left": room.x0 == part.x0,
    }[facing]
    if not touches:
        return
    if facing in ("top", "bottom"):
        door = min(int(rng.integers(door_cells[0], door_cells[1] + 1)), room.x1 - room.x0)
        a = int(rng.integers(room.x0, room.x1 - door + 1))
        rows = slice(room.y1, room.y1 + t) if facing == "top" else slice(room.y0 - t, room.y0)
        cells[rows, a : a + door] = FREE
    else:
        door = min(int(rng.integers(door_cells[0], door_cells[1] + 1)), room.y1 - room.y0)
        a = int(rng.integers(room.y0, room.y1 - door + 1))
        cols = slice(room.x1, room.x1 + t) if facing == "right" else slice(room.x0 - t, room.x0)
        cells[a : a + door, cols] = FREE


def procedural_building(
    seed: int,
    size_m: tuple[float, float] = (60.0, 60.0),
    resolution_m: float = 0.5,
    *,
    min_room_m: float = 8.0,
    max_room_m: float = 24.0,
    door_width_m: tuple[float, float] = (2.0, 3.0),
    corridor: bool = True,
) -> OccupancyGrid:
    """A seeded random building of ``size_m = (width, height)`` [m], named ``f"procedural-{seed}"``.

    Inside an outer wall, an optional main corridor (3-4 m wide, horizontal or
    vertical, near the middle, running wall to wall) splits the floor in two;
    each part is divided recursively by walls into rooms at least
    ``min_room_m`` wide (parts bigger than ``max_room_m`` are always split),
    every dividing wall getting one door ``door_width_m`` wide (never crossed
    by a later wall), and every room along the corridor a door onto it. So
    all free space is connected. ``start_m`` is the free cell centre nearest
    the bottom middle of the building. Only ``numpy.random.default_rng(seed)``
    is used: the same arguments always give the same grid.
    """
    res = _check_resolution(resolution_m)
    try:
        width_m, height_m = (float(v) for v in size_m)
    except (TypeError, ValueError):
        raise ConfigError(f"must be (width, height) in metres, got {size_m!r}", "size_m") from None
    if not (0 < door_width_m[0] <= door_width_m[1]):
        raise ConfigError(f"must be (low, high) with 0 < low <= high, got {door_width_m!r}", "door_width_m")
    if not (min_room_m > 0 and max_room_m > 0):
        raise ConfigError(f"must be positive, got {min_room_m!r} and {max_room_m!r}", "min_room_m/max_room_m")
    t = wall_thickness_cells(res)
    nx, ny = _cells(width_m, res), _cells(height_m, res)
    min_room = max(2, _cells(min_room_m, res))
    max_room = max(min_room, _cells(max_room_m, res))
    door_cells = (max(2, _cells(door_width_m[0], res)), max(2, _cells(door_width_m[1], res)))
    if not (math.isfinite(width_m) and math.isfinite(height_m)) or min(nx, ny) < 2 * t + min_room:
        raise ConfigError(f"{size_m!r} m is too small for one {min_room_m} m room inside the walls", "size_m")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"must be a non-negative integer, got {seed!r}", "seed")
    rng = np.random.default_rng(seed)

    cells = np.full((ny, nx), FREE, dtype=np.int8)
    cells[:t, :] = OCCUPIED
    cells[-t:, :] = OCCUPIED
    cells[:, :t] = OCCUPIED
    cells[:, -t:] = OCCUPIED

    # The main corridor, from outer wall to outer wall, with a wall on each side.
    corridor_cells = _cells(float(rng.uniform(3.0, 4.0)), res)
    vertical_corridor = bool(rng.random() < 0.5)
    along = nx if vertical_corridor else ny  # the span the corridor's position is chosen in
    # c0, the corridor's first free cell, leaves room for min_room on both sides; prefer the middle third.
    lo, hi = 2 * t + min_room, along - 2 * t - min_room - corridor_cells
    parts: list[tuple[_Room, str]]  # (part of the floor, its edge along the corridor or "")
    if corridor and lo <= hi:
        mid_lo, mid_hi = max(lo, along // 3 - corridor_cells // 2), min(hi, 2 * along // 3 - corridor_cells // 2)
        if mid_lo <= mid_hi:
            lo, hi = mid_lo, mid_hi
        c0 = int(rng.integers(lo, hi + 1))
        c1 = c0 + corridor_cells
        if vertical_corridor:
            cells[:, c0 - t : c0] = OCCUPIED
            cells[:, c1 : c1 + t] = OCCUPIED
            parts = [(_Room(t, c0 - t, t, ny - t), "right"), (_Room(c1 + t, nx - t, t, ny - t), "left")]
        else:
            cells[c0 - t : c0, :] = OCCUPIED
            cells[c1 : c1 + t, :] = OCCUPIED
            parts = [(_Room(t, nx - t, t, c0 - t), "top"), (_Room(t, nx - t, c1 + t, ny - t), "bottom")]
    else:
        parts = [(_Room(t, nx - t, t, ny - t), "")]

    for part, facing in parts:
        rooms: list[_Room] = []
        _subdivide(cells, part, rng, t, min_room, max_room, door_cells, rooms)
        if facing:
            for room in rooms:
                _door_onto_corridor(cells, part, room, facing, t, door_cells, rng)

    geometry = GridGeometry(res, (0.0, 0.0), cells.shape)
    free_ixy = np.argwhere(cells == FREE)[:, ::-1]  # (ix, iy)
    target_m = np.array([width_m / 2.0, t * res + 1.0])
    centres_m = geometry.cell_to_world(free_ixy)
    order = np.lexsort((free_ixy[:, 0], free_ixy[:, 1], np.round(np.hypot(*(centres_m - target_m).T), 9)))
    start_m = tuple(float(v) for v in centres_m[order[0]])
    grid = OccupancyGrid(geometry, cells, start_m=start_m, name=f"procedural-{seed}")
    if not np.array_equal(grid.reachable_free(), grid.free):  # pragma: no cover - guaranteed by construction
        raise MapError(f"procedural building {seed} has unreachable free space")
    return grid


# -- by name -------------------------------------------------------------------------


def builtin_map(name: str, resolution_m: float = 0.5) -> OccupancyGrid:
    """A built-in map by name: ``"paper"``, ``"procedural:<seed>"`` (seed a non-negative integer; 60 m x
    60 m) or ``"procedural:<seed>:<width>x<height>"`` (its size in metres, e.g. ``procedural:7:224x224``)."""
    if not isinstance(name, str):
        raise MapError(f"map name must be a string, got {name!r}")
    if name == "paper":
        return paper_map(resolution_m)
    kind, sep, rest = name.partition(":")
    if kind == "procedural" and sep:
        seed_text, _, size_text = rest.partition(":")
        if not seed_text.strip().isdigit():
            raise MapError(f"built-in map {name!r}: seed must be a non-negative integer, got {seed_text!r}")
        if not size_text:
            return procedural_building(int(seed_text), resolution_m=resolution_m)
        try:
            width_m, height_m = (float(v) for v in size_text.lower().split("x"))
        except ValueError:
            raise MapError(f"built-in map {name!r}: size must be <width>x<height> in metres, "
                           f"got {size_text!r}") from None
        if not (math.isfinite(width_m) and math.isfinite(height_m) and width_m > 0 and height_m > 0):
            raise MapError(f"built-in map {name!r}: size must be positive and finite, got {size_text!r}")
        try:
            return procedural_building(int(seed_text), (width_m, height_m), resolution_m=resolution_m)
        except ConfigError as e:
            raise MapError(f"built-in map {name!r}: {e}") from None
    raise MapError(f"unknown built-in map {name!r}; expected 'paper', 'procedural:<seed>' or "
                   f"'procedural:<seed>:<width>x<height>'")


# -- fleet start poses -----------------------------------------------------------------


def _grid_steps_from(mask: np.ndarray, start_iy: int, start_ix: int) -> np.ndarray:
    """4-connected path length in cells from the start cell over ``mask`` (inf where unreachable)."""
    ny, nx = mask.shape
    index = np.arange(mask.size).reshape(mask.shape)
    right = mask[:, :-1] & mask[:, 1:]
    up = mask[:-1, :] & mask[1:, :]
    rows = np.concatenate([index[:, :-1][right], index[:-1, :][up]])
    cols = np.concatenate([index[:, 1:][right], index[1:, :][up]])
    graph = sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(mask.size, mask.size))
    steps = csgraph.dijkstra(graph, directed=False, indices=start_iy * nx + start_ix, unweighted=True)
    return steps.reshape(ny, nx)


def start_poses(
    grid: OccupancyGrid,
    n: int,
    spacing_m: float = 1.0,
    rng: np.random.Generator | int | None = None,
) -> np.ndarray:
    """``n`` distinct free start points ``(n, 2)`` [m] for a fleet, packed around ``grid.start_m``.

    Points are taken from a square lattice of pitch ``spacing_m`` through
    ``start_m``, keeping those in the free space reachable from the start,
    preferring those at least ``spacing_m / 2`` from any wall or unknown or
    unreachable cell (when there are enough of them), nearest
    first by path length (then straight-line distance, then y, then x). With
    ``rng`` (a Generator or a seed) each point is jittered by less than
    ``spacing_m / 4`` per axis, staying in reachable free space. Any two
    points are at least ``spacing_m / 2`` apart. Deterministic when ``rng``
    is None. Raises :class:`ConfigError` if there is not room for ``n``.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ConfigError(f"must be a non-negative integer, got {n!r}", "n")
    if not (math.isfinite(spacing_m) and spacing_m > 0):
        raise ConfigError(f"must be a positive finite number, got {spacing_m!r}", "spacing_m")
    if grid.start_m is None:
        raise MapError(f"map {grid.name!r} has no start point")
    n = int(n)
    geometry = grid.geometry
    start = np.asarray(grid.start_m, dtype=float)
    reachable = grid.reachable_free()
    start_ix, start_iy = geometry.world_to_cell(start)
    steps = _grid_steps_from(reachable, int(start_iy), int(start_ix))
    # A lower bound on how far any point of a cell is from space outside the reachable free space.
    clearance_m = (ndimage.distance_transform_edt(reachable) - 1.0) * geometry.resolution_m

    # The lattice points inside the grid.
    x_min, x_max, y_min, y_max = geometry.extent_m
    i = np.arange(math.floor((x_min - start[0]) / spacing_m), math.ceil((x_max - start[0]) / spacing_m) + 1)
    j = np.arange(math.floor((y_min - start[1]) / spacing_m), math.ceil((y_max - start[1]) / spacing_m) + 1)
    gi, gj = np.meshgrid(i, j)
    points = start + spacing_m * np.stack([gi.ravel(), gj.ravel()], axis=-1)
    ixy = geometry.world_to_cell(points)
    inside = geometry.inside(ixy)
    points, ixy = points[inside], ixy[inside]
    ok = reachable[ixy[:, 1], ixy[:, 0]]
    points, ixy = points[ok], ixy[ok]
    roomy = clearance_m[ixy[:, 1], ixy[:, 0]] >= spacing_m / 2.0
    if roomy.sum() >= n:
        points, ixy = points[roomy], ixy[roomy]
    if len(points) < n:
        raise ConfigError(
            f"only {len(points)} start points {spacing_m} m apart fit in map {grid.name!r}, asked for {n}", "n"
        )
    path = steps[ixy[:, 1], ixy[:, 0]]
    dist = np.round(np.hypot(*(points - start).T), 9)
    order = np.lexsort((points[:, 0], points[:, 1], dist, path))
    chosen = points[order[:n]].copy()

    if rng is not None and n:
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        jitter = gen.uniform(-spacing_m / 4.0, spacing_m / 4.0, size=chosen.shape)
        moved = chosen + jitter
        mixy = geometry.world_to_cell(moved)
        keep = geometry.inside(mixy)
        keep[keep] = reachable[mixy[keep][:, 1], mixy[keep][:, 0]]
        chosen[keep] = moved[keep]
    return chosen


def spread_poses(grid: OccupancyGrid, n: int) -> np.ndarray:
    """``n`` start points ``(n, 2)`` [m] spread over the whole building, one team at its steady density.

    Farthest-point sampling over the centres of the free cells reachable
    from ``grid.start_m`` that are at least 0.5 m from any other cell
    (all reachable cells if fewer than ``n`` are): the first point is the
    start's cell (or the candidate nearest the start), each next one the
    cell whose Euclidean distance to the points taken is largest (ties: the
    lowest row, then column). ``n``
    points over a free area ``A`` end up about ``sqrt(A / n)`` apart, so a
    fleet sized by its free area per robot starts with the few radio
    neighbours it has once it has spread out, instead of a clump of ``n``.
    Deterministic. Raises :class:`ConfigError` if there are fewer than
    ``n`` such cells.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ConfigError(f"must be a non-negative integer, got {n!r}", "n")
    if grid.start_m is None:
        raise MapError(f"map {grid.name!r} has no start point")
    geometry = grid.geometry
    reachable = grid.reachable_free()
    clearance_m = (ndimage.distance_transform_edt(reachable) - 1.0) * geometry.resolution_m
    roomy = reachable & (clearance_m >= 0.5)
    cells = roomy if int(roomy.sum()) >= n else reachable
    iy, ix = np.nonzero(cells)  # row-major: ties go to the lowest row, then column
    if len(iy) < int(n):
        raise ConfigError(f"only {len(iy)} free cells in map {grid.name!r}, asked for {n} spread robots", "n")
    centres_m = geometry.cell_to_world(np.stack([ix, iy], axis=-1))
    start_ix, start_iy = geometry.world_to_cell(np.asarray(grid.start_m, dtype=float))
    at_start = np.nonzero((ix == start_ix) & (iy == start_iy))[0]
    first = int(at_start[0]) if len(at_start) else int(np.argmin(np.hypot(*(centres_m - grid.start_m).T)))
    chosen = [first]
    nearest_m2 = np.full(len(iy), np.inf)
    for _ in range(int(n) - 1):
        nearest_m2 = np.minimum(nearest_m2, np.sum((centres_m - centres_m[chosen[-1]]) ** 2, axis=-1))
        chosen.append(int(np.argmax(nearest_m2)))
    return centres_m[chosen[:int(n)]].reshape(-1, 2).copy()
