"""Occupancy grid: the world's ground-truth map (free / occupied / unknown)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from protocol.errors import MapError
from protocol.grid import FREE, OCCUPIED, UNKNOWN, GridGeometry

__all__ = ["OccupancyGrid", "FREE", "OCCUPIED", "UNKNOWN"]


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """Cell states ``cells[iy, ix]`` (int8: FREE, OCCUPIED, UNKNOWN) on a geometry.

    ``start_m`` is where the fleet starts (a free point), if the map says.
    """

    geometry: GridGeometry
    cells: np.ndarray
    start_m: tuple[float, float] | None = None
    name: str = ""

    def __post_init__(self) -> None:
        cells = np.ascontiguousarray(self.cells, dtype=np.int8)
        if cells.shape != self.geometry.shape:
            raise MapError(f"cells have shape {cells.shape}, geometry says {self.geometry.shape}")
        bad = ~np.isin(cells, (FREE, OCCUPIED, UNKNOWN))
        if bad.any():
            raise MapError(f"cells hold {int(bad.sum())} values other than FREE/OCCUPIED/UNKNOWN")
        cells.setflags(write=False)
        object.__setattr__(self, "cells", cells)
        if self.start_m is not None:
            start = (float(self.start_m[0]), float(self.start_m[1]))
            object.__setattr__(self, "start_m", start)
            if not self.is_free(np.array(start)):
                raise MapError(f"start {start} is not in free space")

    @property
    def resolution_m(self) -> float:
        return self.geometry.resolution_m

    @property
    def free(self) -> np.ndarray:
        return self.cells == FREE

    @property
    def occupied(self) -> np.ndarray:
        return self.cells == OCCUPIED

    def state_at(self, xy_m: np.ndarray) -> np.ndarray:
        """Cell state at world points ``(..., 2)``; points off the grid read OCCUPIED."""
        ixy = self.geometry.world_to_cell(xy_m)
        ok = self.geometry.inside(ixy)
        out = np.full(ok.shape, OCCUPIED, dtype=np.int8)
        out[ok] = self.cells[ixy[ok][:, 1], ixy[ok][:, 0]] if ok.ndim else self.cells[ixy[1], ixy[0]]
        return out

    def is_free(self, xy_m: np.ndarray) -> np.ndarray:
        return self.state_at(xy_m) == FREE

    def reachable_free(self, from_m: tuple[float, float] | None = None) -> np.ndarray:
        """Mask of the free cells 4-connected to ``from_m`` (default: ``start_m``)."""
        from_m = from_m if from_m is not None else self.start_m
        if from_m is None:
            raise MapError("reachable_free needs a start point: the map has none")
        labels, _ = ndimage.label(self.free)
        ix, iy = self.geometry.world_to_cell(np.asarray(from_m))
        if not self.geometry.inside(np.array([ix, iy])) or labels[iy, ix] == 0:
            raise MapError(f"point {from_m} is not in free space")
        return labels == labels[iy, ix]


def with_default_start(grid: OccupancyGrid) -> OccupancyGrid:
    """The grid with a start point: its own, or the most open free cell of its largest free region.

    "Most open" is the cell farthest from any non-free cell (Euclidean
    distance transform), lowest flat index on ties, so the choice is
    deterministic. ROS maps carry no start point; this gives them one.
    """
    if grid.start_m is not None:
        return grid
    labels, n = ndimage.label(grid.free)
    if n == 0:
        raise MapError(f"map {grid.name or '(unnamed)'} has no free cells")
    sizes = np.bincount(labels.ravel())[1:]
    biggest = labels == (1 + int(np.argmax(sizes)))
    clearance = ndimage.distance_transform_edt(biggest)
    iy, ix = np.unravel_index(int(np.argmax(clearance)), clearance.shape)
    start = grid.geometry.cell_to_world(np.array([ix, iy]))
    return OccupancyGrid(grid.geometry, grid.cells, start_m=(float(start[0]), float(start[1])), name=grid.name)
