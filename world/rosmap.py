"""Load maps in the ROS ``map_server`` format (a YAML file plus an image).

The YAML file names the image and says how to read it::

    image: intel.pgm            # relative to the YAML file's folder, or absolute
    resolution: 0.05            # metres per pixel
    origin: [0.0, 0.0, 0.0]     # pose (x, y, yaw) of the lower-left pixel [m, m, rad]
    negate: 0                   # 0/1 (or false/true): swap black and white
    occupied_thresh: 0.65
    free_thresh: 0.196
    mode: trinary               # optional: trinary (default), scale or raw

How pixels become cells (``v`` is the pixel value on a 0..255 scale; colour
pixels are the mean of their colour channels, alpha is ignored; 16-bit grey
images are rescaled to 0..255):

- ``trinary`` and ``scale``: the occupancy is ``p = (255 - v) / 255``, or
  ``p = v / 255`` when ``negate`` is set. ``p > occupied_thresh`` is OCCUPIED,
  ``p < free_thresh`` is FREE, anything else is UNKNOWN. (In ROS, ``scale``
  keeps the in-between values as a probability; scout's grids are ternary, so
  they are UNKNOWN here and the two modes load identically. ROS also makes
  transparent pixels unknown in ``scale`` mode; scout ignores alpha.)
- ``raw``: the pixel value is the occupancy in percent, as in ROS 2 Nav2
  (``negate`` does not apply). With ``v`` rounded to an integer: ``v > 100``
  (e.g. 255, ROS's "unknown") is UNKNOWN; otherwise, with ``p = v / 100``,
  ``p >= occupied_thresh`` is OCCUPIED, else ``p <= free_thresh`` is FREE,
  else UNKNOWN. The comparisons are inclusive so that 0 is always free and 100
  always occupied.

Image row 0 is the *top* of the map, so rows are flipped to make ``iy`` grow
with ``y``. Maps whose origin has a non-zero yaw are rejected.

Every problem with the files is reported as one :class:`MapError` that names
the file and the problem; no other exception escapes for a bad file.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from PIL import Image

from protocol.errors import ConfigError, MapError
from protocol.grid import FREE, OCCUPIED, UNKNOWN, GridGeometry
from world.grid import OccupancyGrid

__all__ = ["load_ros_map", "MODES"]

MODES = ("trinary", "scale", "raw")
REQUIRED_KEYS = ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh")

#: Tolerance on the origin's yaw [rad]: larger means a rotated map, unsupported.
YAW_TOLERANCE_RAD = 1e-9

_EIGHT_BIT_MODES = {"1", "L", "LA", "P", "PA", "RGB", "RGBA", "RGBX", "RGBa", "La"}
_SIXTEEN_BIT_MODES = {"I", "I;16", "I;16L", "I;16B", "I;16N"}


def load_ros_map(yaml_path: str | os.PathLike[str], start_m: tuple[float, float] | None = None) -> OccupancyGrid:
    """Load a ROS map_server map (YAML + PGM/PNG image) as an :class:`OccupancyGrid`.

    ``start_m`` [m] is stored on the grid (it must be a free point). The grid
    is named after the YAML file's stem. Raises :class:`MapError` for any
    missing, broken or inconsistent file.
    """
    yaml_path = Path(yaml_path)
    meta = _read_yaml(yaml_path)
    resolution_m = _positive_number(meta, "resolution", yaml_path)
    origin_m = _origin(meta, yaml_path)
    negate = _flag(meta, "negate", yaml_path)
    occupied_thresh = _fraction(meta, "occupied_thresh", yaml_path)
    free_thresh = _fraction(meta, "free_thresh", yaml_path)
    if free_thresh > occupied_thresh:
        raise MapError(
            f"{yaml_path}: free_thresh ({free_thresh}) is greater than occupied_thresh ({occupied_thresh})"
        )
    mode = meta.get("mode", "trinary")
    if mode not in MODES:
        raise MapError(f"{yaml_path}: unknown mode {mode!r}; expected one of {', '.join(MODES)}")
    image_path = _image_path(meta, yaml_path)
    value = _read_image(image_path, yaml_path)  # float, 0..255, row 0 at the top

    if mode == "raw":
        percent = np.rint(value)
        occ = percent / 100.0
        cells = np.where(
            percent > 100,
            UNKNOWN,
            np.where(occ >= occupied_thresh, OCCUPIED, np.where(occ <= free_thresh, FREE, UNKNOWN)),
        )
    else:
        occ = value / 255.0 if negate else (255.0 - value) / 255.0
        cells = np.where(occ > occupied_thresh, OCCUPIED, np.where(occ < free_thresh, FREE, UNKNOWN))
    cells = np.flipud(cells).astype(np.int8)

    try:
        geometry = GridGeometry(resolution_m, origin_m, cells.shape)
    except ConfigError as exc:  # pragma: no cover - inputs are validated above
        raise MapError(f"{yaml_path}: {exc}") from exc
    return OccupancyGrid(geometry, cells, start_m=start_m, name=yaml_path.stem)


# -- YAML fields ------------------------------------------------------------


def _read_yaml(yaml_path: Path) -> dict[str, Any]:
    if not yaml_path.is_file():
        raise MapError(f"{yaml_path}: map YAML file does not exist (or is not a file)")
    try:
        text = yaml_path.read_text(encoding="utf-8")
        meta = yaml.safe_load(text)
    except (OSError, UnicodeDecodeError) as exc:
        raise MapError(f"{yaml_path}: cannot read map YAML file: {exc}") from exc
    except yaml.YAMLError as exc:
        raise MapError(f"{yaml_path}: not valid YAML: {exc}") from exc
    if not isinstance(meta, dict):
        raise MapError(f"{yaml_path}: map YAML must be a mapping of keys, got {type(meta).__name__}")
    missing = [key for key in REQUIRED_KEYS if key not in meta]
    if missing:
        raise MapError(f"{yaml_path}: missing key(s) {', '.join(missing)}")
    return meta


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _finite_number(meta: dict[str, Any], key: str, yaml_path: Path) -> float:
    value = meta[key]
    if not _is_number(value):
        raise MapError(f"{yaml_path}: {key} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise MapError(f"{yaml_path}: {key} must be finite, got {value!r}")
    return value


def _positive_number(meta: dict[str, Any], key: str, yaml_path: Path) -> float:
    value = _finite_number(meta, key, yaml_path)
    if value <= 0:
        raise MapError(f"{yaml_path}: {key} must be positive, got {value!r}")
    return value


def _fraction(meta: dict[str, Any], key: str, yaml_path: Path) -> float:
    value = _finite_number(meta, key, yaml_path)
    if not 0.0 <= value <= 1.0:
        raise MapError(f"{yaml_path}: {key} must lie in [0, 1], got {value!r}")
    return value


def _flag(meta: dict[str, Any], key: str, yaml_path: Path) -> bool:
    value = meta[key]
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    raise MapError(f"{yaml_path}: {key} must be 0, 1, true or false, got {value!r}")


def _origin(meta: dict[str, Any], yaml_path: Path) -> tuple[float, float]:
    origin = meta["origin"]
    if (
        not isinstance(origin, (list, tuple))
        or len(origin) not in (2, 3)
        or not all(_is_number(v) and math.isfinite(v) for v in origin)
    ):
        raise MapError(f"{yaml_path}: origin must be a list of 2 or 3 finite numbers [x, y, yaw], got {origin!r}")
    if len(origin) == 3 and abs(float(origin[2])) > YAW_TOLERANCE_RAD:
        raise MapError(f"{yaml_path}: origin yaw is {origin[2]!r}; rotated maps are unsupported (yaw must be 0)")
    return (float(origin[0]), float(origin[1]))


def _image_path(meta: dict[str, Any], yaml_path: Path) -> Path:
    image = meta["image"]
    if not isinstance(image, str) or not image.strip():
        raise MapError(f"{yaml_path}: image must be a file name, got {image!r}")
    path = Path(image)
    return path if path.is_absolute() else yaml_path.parent / path


# -- image ------------------------------------------------------------------


def _read_image(image_path: Path, yaml_path: Path) -> np.ndarray:
    """Pixel values of the image as floats on a 0..255 scale, shape (rows, cols)."""
    if not image_path.is_file():
        raise MapError(f"{yaml_path}: map image {image_path} does not exist (or is not a file)")
    try:
        with Image.open(image_path) as img:
            img.load()
            mode = img.mode
            if mode in ("P", "PA"):
                img = img.convert("RGBA")
            elif mode == "1":
                img = img.convert("L")
            array = np.asarray(img)
    except Exception as exc:  # PIL raises many types for corrupt files; all mean "unreadable"
        raise MapError(f"{yaml_path}: cannot read map image {image_path}: {exc}") from exc

    if mode in _SIXTEEN_BIT_MODES:
        if array.ndim != 2 or array.size and (array.min() < 0 or array.max() > 65535):
            raise MapError(f"{yaml_path}: map image {image_path} has {mode} pixels outside 16 bits")
        value = array.astype(np.float64) / 257.0  # 65535 / 257 = 255
    elif mode in _EIGHT_BIT_MODES:
        value = array.astype(np.float64)
        if value.ndim == 3:  # drop alpha (or padding), average the colour channels
            channels = 1 if mode in ("LA", "La") else 3
            value = value[..., :channels].mean(axis=-1)
    else:
        raise MapError(f"{yaml_path}: map image {image_path} has unsupported pixel mode {mode!r}")
    if value.ndim != 2 or value.size == 0:
        raise MapError(f"{yaml_path}: map image {image_path} is empty or not two-dimensional")
    return value
