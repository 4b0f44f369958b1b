"""Tests of the ROS map_server loader and saver (world/rosmap.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from helpers import save_ros_map
from protocol.errors import MapError
from protocol.grid import FREE, OCCUPIED, UNKNOWN, GridGeometry
from world.grid import OccupancyGrid
from world.rosmap import load_ros_map

DATA = Path(__file__).parent / "data"
INTEL_YAML = DATA / "intel" / "intel.yaml"

F, O, U = int(FREE), int(OCCUPIED), int(UNKNOWN)


def read_pgm(path: Path) -> np.ndarray:
    """An independent binary-PGM (P5, 8-bit) reader: rows top to bottom."""
    data = path.read_bytes()
    fields: list[bytes] = []
    pos = 0
    while len(fields) < 4:
        while data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            pos = data.index(b"\n", pos) + 1
            continue
        end = pos
        while not data[end : end + 1].isspace():
            end += 1
        fields.append(data[pos:end])
        pos = end
    pos += 1  # the single whitespace byte after maxval
    magic, width, height, maxval = fields[0], int(fields[1]), int(fields[2]), int(fields[3])
    assert magic == b"P5" and maxval == 255
    return np.frombuffer(data, dtype=np.uint8, count=width * height, offset=pos).reshape(height, width)


def write_map(
    folder: Path,
    pixels: np.ndarray | None = None,
    *,
    image_name: str = "map.png",
    **overrides,
) -> Path:
    """Write ``pixels`` (row 0 = top) as an image plus a YAML file; ``overrides`` replace YAML keys
    (a value of ``...`` removes the key)."""
    if pixels is not None:
        Image.fromarray(np.ascontiguousarray(pixels)).save(folder / image_name)
    meta = {
        "image": image_name,
        "resolution": 0.5,
        "origin": [1.0, -2.0, 0.0],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
    }
    meta.update(overrides)
    meta = {k: v for k, v in meta.items() if v is not ...}
    yaml_path = folder / "map.yaml"
    yaml_path.write_text(yaml.safe_dump(meta), encoding="utf-8")
    return yaml_path


# 3 rows x 4 columns, row 0 at the top. With thresholds 0.65 / 0.196:
# v <= 204 is p >= 0.2 (unknown or occupied); v < 89.25 is occupied; v > 205.02 is free.
PIXELS = np.array(
    [
        [0, 254, 205, 255],
        [100, 50, 230, 150],
        [10, 250, 89, 90],
    ],
    dtype=np.uint8,
)
# Expected cells [iy, ix]: iy = 0 is the *bottom* image row.
EXPECTED = np.array(
    [
        [O, F, O, U],  # image row 2
        [U, O, F, U],  # image row 1
        [O, F, U, F],  # image row 0
    ],
    dtype=np.int8,
)


# -- the Intel map -----------------------------------------------------------


def test_intel_map_loads_with_right_geometry():
    grid = load_ros_map(INTEL_YAML)
    pixels = read_pgm(DATA / "intel" / "intel.pgm")
    assert grid.geometry.shape == pixels.shape == (581, 579)
    assert grid.resolution_m == pytest.approx(0.05)
    assert grid.geometry.origin_m == (0.0, 0.0)
    assert grid.name == "intel"
    for state in (FREE, OCCUPIED, UNKNOWN):
        assert (grid.cells == state).sum() > 1000


def test_intel_map_is_flipped_so_iy_grows_upward():
    grid = load_ros_map(INTEL_YAML)
    pixels = read_pgm(DATA / "intel" / "intel.pgm").astype(int)
    ny = pixels.shape[0]
    # Thresholds 0.5 / 0.495: p = (255 - v) / 255 > 0.5 <=> v <= 127; p < 0.495 <=> v >= 129.
    expected = np.where(pixels <= 127, O, np.where(pixels >= 129, F, U))
    # Pick an image row holding all three states, away from the middle, so a missing flip shows.
    row = next(r for r in range(ny // 8, ny) if len(set(expected[r])) == 3)
    assert row != ny - 1 - row
    np.testing.assert_array_equal(grid.cells[ny - 1 - row], expected[row])
    assert not np.array_equal(grid.cells[row], expected[row])
    np.testing.assert_array_equal(grid.cells, expected[::-1])


def test_intel_map_accepts_a_start():
    grid = load_ros_map(INTEL_YAML)
    iy, ix = np.argwhere(grid.free)[len(np.argwhere(grid.free)) // 2]
    start = tuple(grid.geometry.cell_to_world(np.array([ix, iy])))
    grid = load_ros_map(str(INTEL_YAML), start_m=start)
    assert grid.start_m == pytest.approx(start)
    assert grid.reachable_free().any()


# -- small images --------------------------------------------------------------


def test_small_image_cell_states_and_flip(tmp_path):
    grid = load_ros_map(write_map(tmp_path, PIXELS))
    assert grid.geometry == GridGeometry(0.5, (1.0, -2.0), (3, 4))
    np.testing.assert_array_equal(grid.cells, EXPECTED)
    # The top-left pixel (0, black) is the cell at the top-left of the world.
    assert grid.state_at(np.array([1.1, -2.0 + 3 * 0.5 - 0.1])) == OCCUPIED
    # The bottom-right pixel (90) is unknown, at the lower-right corner.
    assert grid.state_at(np.array([1.0 + 4 * 0.5 - 0.1, -1.9])) == UNKNOWN


def test_pgm_image_and_absolute_path(tmp_path):
    Image.fromarray(PIXELS).save(tmp_path / "abs.pgm")
    sub = tmp_path / "sub"
    sub.mkdir()
    grid = load_ros_map(write_map(sub, image=str(tmp_path / "abs.pgm")))
    np.testing.assert_array_equal(grid.cells, EXPECTED)


def test_image_in_subfolder_is_relative_to_yaml(tmp_path):
    (tmp_path / "img").mkdir()
    Image.fromarray(PIXELS).save(tmp_path / "img" / "m.pgm")
    grid = load_ros_map(write_map(tmp_path, image="img/m.pgm"))
    np.testing.assert_array_equal(grid.cells, EXPECTED)


def test_two_element_origin(tmp_path):
    grid = load_ros_map(write_map(tmp_path, PIXELS, origin=[3, 4]))
    assert grid.geometry.origin_m == (3.0, 4.0)


@pytest.mark.parametrize("negate", [1, True])
def test_negate_swaps_black_and_white(tmp_path, negate):
    grid = load_ros_map(write_map(tmp_path, PIXELS, negate=negate))
    expected = load_ros_map(write_map(tmp_path, 255 - PIXELS, negate=0)).cells
    np.testing.assert_array_equal(grid.cells, expected)
    # Black (0) is free and white (255) occupied when negated.
    assert grid.cells[2, 0] == FREE and grid.cells[2, 3] == OCCUPIED


def test_colour_images_are_averaged_and_alpha_ignored(tmp_path):
    grey = np.array([[0, 255, 150]], dtype=np.uint8)
    rgb = np.zeros((1, 3, 3), dtype=np.uint8)
    rgb[0, 0] = (0, 0, 0)  # mean 0: occupied
    rgb[0, 1] = (255, 255, 255)  # mean 255: free
    rgb[0, 2] = (255, 195, 0)  # mean 150: unknown; max 255 would be free, min 0 occupied
    rgba = np.concatenate([rgb, np.array([[[0], [7], [255]]], dtype=np.uint8)], axis=-1)
    la = np.stack([grey, np.array([[0, 0, 0]], dtype=np.uint8)], axis=-1)
    expected = np.array([[O, F, U]], dtype=np.int8)
    for name, pixels in (("rgb.png", rgb), ("rgba.png", rgba), ("la.png", la)):
        grid = load_ros_map(write_map(tmp_path, pixels, image_name=name))
        np.testing.assert_array_equal(grid.cells, expected, err_msg=name)


def test_palette_and_one_bit_images(tmp_path):
    pixels = np.array([[0, 255], [255, 0]], dtype=np.uint8)
    Image.fromarray(pixels).convert("P").save(tmp_path / "p.png")
    Image.fromarray(pixels).convert("1").save(tmp_path / "b.png")
    expected = np.array([[F, O], [O, F]], dtype=np.int8)  # flipped
    for name in ("p.png", "b.png"):
        grid = load_ros_map(write_map(tmp_path, image_name=name))
        np.testing.assert_array_equal(grid.cells, expected, err_msg=name)


def test_sixteen_bit_grey_is_rescaled(tmp_path):
    pixels = np.array([[0, 65535, 205 * 257]], dtype=np.uint16)
    Image.fromarray(pixels).save(tmp_path / "deep.png")
    grid = load_ros_map(write_map(tmp_path, image_name="deep.png"))
    np.testing.assert_array_equal(grid.cells, [[O, F, U]])


def test_thresholds_are_strict_at_the_exact_value(tmp_path):
    # p = (255 - v) / 255 exactly equal to a threshold is neither free nor occupied.
    pixels = np.array([[99, 100, 101, 199, 200, 201]], dtype=np.uint8)
    occ = (255 - 100) / 255
    free = (255 - 200) / 255
    grid = load_ros_map(write_map(tmp_path, pixels, occupied_thresh=occ, free_thresh=free))
    np.testing.assert_array_equal(grid.cells, [[O, U, U, U, U, F]])


def test_equal_thresholds_leave_only_the_exact_value_unknown(tmp_path):
    pixels = np.array([[127, 128, 129]], dtype=np.uint8)
    t = (255 - 128) / 255
    grid = load_ros_map(write_map(tmp_path, pixels, occupied_thresh=t, free_thresh=t))
    np.testing.assert_array_equal(grid.cells, [[O, U, F]])


def test_extreme_thresholds(tmp_path):
    pixels = np.array([[0, 128, 255]], dtype=np.uint8)
    # free_thresh 0: nothing is free; occupied_thresh 1: nothing is occupied.
    grid = load_ros_map(write_map(tmp_path, pixels, occupied_thresh=1.0, free_thresh=0.0))
    np.testing.assert_array_equal(grid.cells, [[U, U, U]])


def test_scale_mode_matches_trinary_with_unknown_in_between(tmp_path):
    trinary = load_ros_map(write_map(tmp_path, PIXELS, mode="trinary")).cells
    scale = load_ros_map(write_map(tmp_path, PIXELS, mode="scale")).cells
    default = load_ros_map(write_map(tmp_path, PIXELS)).cells
    np.testing.assert_array_equal(scale, trinary)
    np.testing.assert_array_equal(default, trinary)


def test_raw_mode_reads_percentages(tmp_path):
    pixels = np.array([[0, 19, 20, 50, 64, 65, 100, 101, 255]], dtype=np.uint8)
    grid = load_ros_map(write_map(tmp_path, pixels, mode="raw", occupied_thresh=0.65, free_thresh=0.19))
    np.testing.assert_array_equal(grid.cells, [[F, F, U, U, U, O, O, U, U]])
    # negate does not apply in raw mode (as in ROS 2 Nav2).
    negated = load_ros_map(
        write_map(tmp_path, pixels, mode="raw", negate=1, occupied_thresh=0.65, free_thresh=0.19)
    )
    np.testing.assert_array_equal(negated.cells, grid.cells)


def test_raw_mode_endpoints_are_always_definite(tmp_path):
    pixels = np.array([[0, 100]], dtype=np.uint8)
    grid = load_ros_map(write_map(tmp_path, pixels, mode="raw", occupied_thresh=1.0, free_thresh=0.0))
    np.testing.assert_array_equal(grid.cells, [[F, O]])


# -- broken files ----------------------------------------------------------------


def good_map(tmp_path: Path, **overrides) -> Path:
    return write_map(tmp_path, PIXELS, **overrides)


BAD_FIELDS = [
    ({"image": ...}, "image"),
    ({"resolution": ...}, "resolution"),
    ({"origin": ...}, "origin"),
    ({"negate": ...}, "negate"),
    ({"occupied_thresh": ...}, "occupied_thresh"),
    ({"free_thresh": ...}, "free_thresh"),
    ({"image": 3}, "image"),
    ({"image": ""}, "image"),
    ({"image": "nope.png"}, "does not exist"),
    ({"resolution": "0.05"}, "resolution must be a number"),
    ({"resolution": True}, "resolution must be a number"),
    ({"resolution": None}, "resolution must be a number"),
    ({"resolution": 0}, "resolution must be positive"),
    ({"resolution": -0.1}, "resolution must be positive"),
    ({"resolution": float("nan")}, "resolution must be finite"),
    ({"resolution": float("inf")}, "resolution must be finite"),
    ({"origin": [1.0]}, "origin"),
    ({"origin": [1.0, 2.0, 0.0, 0.0]}, "origin"),
    ({"origin": "0 0 0"}, "origin"),
    ({"origin": [1.0, "a", 0.0]}, "origin"),
    ({"origin": [1.0, float("nan"), 0.0]}, "origin"),
    ({"origin": {"x": 1, "y": 2}}, "origin"),
    ({"origin": [0.0, 0.0, 0.1]}, "rotated maps are unsupported"),
    ({"origin": [0.0, 0.0, -3.14159]}, "rotated maps are unsupported"),
    ({"occupied_thresh": "high"}, "occupied_thresh must be a number"),
    ({"free_thresh": [0.1]}, "free_thresh must be a number"),
    ({"occupied_thresh": 1.5}, "occupied_thresh must lie in [0, 1]"),
    ({"free_thresh": -0.01}, "free_thresh must lie in [0, 1]"),
    ({"free_thresh": float("nan")}, "free_thresh must be finite"),
    ({"free_thresh": 0.7, "occupied_thresh": 0.6}, "free_thresh (0.7) is greater than occupied_thresh (0.6)"),
    ({"mode": "probabilistic"}, "unknown mode 'probabilistic'"),
    ({"mode": 3}, "unknown mode 3"),
    ({"negate": 2}, "negate must be 0, 1, true or false"),
    ({"negate": "no way"}, "negate must be 0, 1, true or false"),
    ({"negate": 0.5}, "negate must be 0, 1, true or false"),
]


@pytest.mark.parametrize(("overrides", "message"), BAD_FIELDS, ids=[m for _, m in BAD_FIELDS])
def test_bad_yaml_fields_raise_map_error(tmp_path, overrides, message):
    yaml_path = good_map(tmp_path, **overrides)
    with pytest.raises(MapError) as info:
        load_ros_map(yaml_path)
    text = str(info.value)
    assert message in text
    assert str(yaml_path) in text


def test_missing_keys_are_all_named(tmp_path):
    yaml_path = good_map(tmp_path, resolution=..., free_thresh=...)
    with pytest.raises(MapError, match="missing key.*resolution, free_thresh"):
        load_ros_map(yaml_path)


def test_missing_yaml(tmp_path):
    with pytest.raises(MapError, match="does not exist") as info:
        load_ros_map(tmp_path / "absent.yaml")
    assert "absent.yaml" in str(info.value)


def test_yaml_path_is_a_folder(tmp_path):
    with pytest.raises(MapError, match="does not exist"):
        load_ros_map(tmp_path)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("image: [unclosed\n", "not valid YAML"),
        ("a: b: c\n", "not valid YAML"),
        ("- just\n- a list\n", "must be a mapping"),
        ("42\n", "must be a mapping"),
        ("", "must be a mapping"),
    ],
)
def test_yaml_not_a_mapping_or_not_yaml(tmp_path, text, message):
    yaml_path = tmp_path / "bad.yaml"
    yaml_path.write_text(text)
    with pytest.raises(MapError, match=message) as info:
        load_ros_map(yaml_path)
    assert "bad.yaml" in str(info.value)


def test_yaml_not_text(tmp_path):
    yaml_path = tmp_path / "binary.yaml"
    yaml_path.write_bytes(b"\xff\xfe\x00\x81garbage")
    with pytest.raises(MapError, match="binary.yaml"):
        load_ros_map(yaml_path)


@pytest.mark.parametrize(
    "content",
    [b"", b"this is not an image", b"P5\n4 3\n255\n\x00\x01", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\x00"],
    ids=["empty", "text", "truncated-pgm", "truncated-png"],
)
def test_unreadable_image(tmp_path, content):
    (tmp_path / "map.png").write_bytes(content)
    yaml_path = write_map(tmp_path)
    with pytest.raises(MapError, match="cannot read map image") as info:
        load_ros_map(yaml_path)
    assert "map.png" in str(info.value)


def test_image_is_a_folder(tmp_path):
    (tmp_path / "map.png").mkdir()
    with pytest.raises(MapError, match="does not exist"):
        load_ros_map(write_map(tmp_path))


def test_unsupported_pixel_mode(tmp_path):
    Image.fromarray(np.zeros((2, 2), dtype=np.float32)).save(tmp_path / "map.tiff")
    with pytest.raises(MapError, match="unsupported pixel mode 'F'"):
        load_ros_map(write_map(tmp_path, image_name="map.tiff"))


def test_start_outside_free_space(tmp_path):
    with pytest.raises(MapError, match="not in free space"):
        load_ros_map(good_map(tmp_path), start_m=(1.1, -0.6))  # the top-left pixel is black


# -- saving -------------------------------------------------------------------


def test_save_load_round_trip(tmp_path):
    rng = np.random.default_rng(7)
    cells = rng.choice(np.array([F, O, U], dtype=np.int8), size=(17, 23))
    grid = OccupancyGrid(GridGeometry(0.05, (-3.25, 12.5), cells.shape), cells, name="x")
    image_path = save_ros_map(grid, tmp_path / "saved.yaml")
    assert image_path == tmp_path / "saved.pgm"
    pixels = read_pgm(image_path)
    np.testing.assert_array_equal(np.unique(pixels), [0, 205, 254])
    np.testing.assert_array_equal(pixels[::-1] == 254, cells == F)
    loaded = load_ros_map(tmp_path / "saved.yaml")
    assert loaded.geometry == grid.geometry
    np.testing.assert_array_equal(loaded.cells, grid.cells)
    assert loaded.name == "saved"


def test_save_round_trip_of_intel_and_png_name(tmp_path):
    grid = load_ros_map(INTEL_YAML)
    save_ros_map(grid, tmp_path / "copy.yaml", image_name="copy.png")
    meta = yaml.safe_load((tmp_path / "copy.yaml").read_text())
    assert meta["image"] == "copy.png"
    assert meta["occupied_thresh"] == 0.65 and meta["free_thresh"] == 0.196 and meta["negate"] == 0
    with Image.open(tmp_path / "copy.png") as img:
        assert img.format == "PNG"
    loaded = load_ros_map(tmp_path / "copy.yaml")
    assert loaded.geometry == grid.geometry
    np.testing.assert_array_equal(loaded.cells, grid.cells)
