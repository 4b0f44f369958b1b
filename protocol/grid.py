"""Grid geometry shared by the world and the robots.

A grid is ``shape = (ny, nx)`` square cells of side ``resolution_m`` whose
lower-left corner sits at ``origin_m = (x0, y0)`` in the world frame. Arrays
are indexed ``[iy, ix]``: row ``iy`` grows with ``y`` (the ROS image flip is
done by the loader). Cells are also addressed by their flat index
``iy * nx + ix``, which is what messages carry.

Cell states (int8), as on the wire: ``FREE = 0``, ``OCCUPIED = 1``,
``UNKNOWN = -1``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.errors import ConfigError

FREE = np.int8(0)
OCCUPIED = np.int8(1)
UNKNOWN = np.int8(-1)


@dataclass(frozen=True)
class GridGeometry:
    """Where a grid lies in the world: cell size [m], lower-left corner [m], shape."""

    resolution_m: float
    origin_m: tuple[float, float]
    shape: tuple[int, int]  # (ny, nx)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.resolution_m) and self.resolution_m > 0):
            raise ConfigError(f"must be a positive finite number, got {self.resolution_m!r}", "resolution_m")
        if len(self.origin_m) != 2 or not all(np.isfinite(v) for v in self.origin_m):
            raise ConfigError(f"must be two finite numbers, got {self.origin_m!r}", "origin_m")
        if len(self.shape) != 2 or min(self.shape) < 1:
            raise ConfigError(f"must be two positive integers, got {self.shape!r}", "shape")
        object.__setattr__(self, "resolution_m", float(self.resolution_m))
        object.__setattr__(self, "origin_m", (float(self.origin_m[0]), float(self.origin_m[1])))
        object.__setattr__(self, "shape", (int(self.shape[0]), int(self.shape[1])))

    @property
    def ny(self) -> int:
        return self.shape[0]

    @property
    def nx(self) -> int:
        return self.shape[1]

    @property
    def size(self) -> int:
        return self.shape[0] * self.shape[1]

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the grid in metres."""
        x0, y0 = self.origin_m
        return (x0, x0 + self.nx * self.resolution_m, y0, y0 + self.ny * self.resolution_m)

    def world_to_cell(self, xy_m: np.ndarray) -> np.ndarray:
        """Cell indices ``(..., 2)`` as ``(ix, iy)`` of world points ``(..., 2)`` [m].

        Points outside the grid give indices outside ``[0, n)``; use
        :meth:`inside` to test.
        """
        xy = np.asarray(xy_m, dtype=float)
        return np.floor((xy - np.asarray(self.origin_m)) / self.resolution_m).astype(np.int64)

    def cell_to_world(self, ixy: np.ndarray) -> np.ndarray:
        """World coordinates [m] of the centres of cells ``(..., 2)`` given as ``(ix, iy)``."""
        ixy = np.asarray(ixy, dtype=float)
        return np.asarray(self.origin_m) + (ixy + 0.5) * self.resolution_m

    def inside(self, ixy: np.ndarray) -> np.ndarray:
        """Boolean mask: which ``(ix, iy)`` indices lie on the grid."""
        ixy = np.asarray(ixy)
        return (ixy[..., 0] >= 0) & (ixy[..., 0] < self.nx) & (ixy[..., 1] >= 0) & (ixy[..., 1] < self.ny)

    def flat(self, ixy: np.ndarray) -> np.ndarray:
        """Flat indices ``iy * nx + ix`` of ``(ix, iy)`` cells."""
        ixy = np.asarray(ixy, dtype=np.int64)
        return ixy[..., 1] * self.nx + ixy[..., 0]

    def unflat(self, flat: np.ndarray) -> np.ndarray:
        """``(ix, iy)`` of flat indices."""
        flat = np.asarray(flat, dtype=np.int64)
        return np.stack([flat % self.nx, flat // self.nx], axis=-1)

    def centres_m(self) -> np.ndarray:
        """World coordinates of all cell centres, shape ``(ny, nx, 2)``."""
        x0, y0 = self.origin_m
        xs = x0 + (np.arange(self.nx) + 0.5) * self.resolution_m
        ys = y0 + (np.arange(self.ny) + 0.5) * self.resolution_m
        gx, gy = np.meshgrid(xs, ys)
        return np.stack([gx, gy], axis=-1)
