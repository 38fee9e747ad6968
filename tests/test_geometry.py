import numpy as np
import pytest
import torch

from pidcrl.geometry import CoordToPixel, PixelGeometry, PixelToCoord, coord_to_pixel, pixel_to_coord
from pidcrl.mazes import MAZES, MazeSpec


def large_maze() -> MazeSpec:
    from gymnasium_robotics.envs.maze.maps import LARGE_MAZE

    return MazeSpec.from_maze_map(LARGE_MAZE, name="Large")


ALL_SPECS = [MAZES[n] for n in sorted(MAZES)] + [large_maze()]


@pytest.mark.parametrize("spec", ALL_SPECS, ids=lambda s: s.name)
@pytest.mark.parametrize("resolution", [32, 64])
def test_from_maze_covers_goal_bounds_with_square_pixels(spec, resolution):
    g = PixelGeometry.from_maze(spec, resolution=resolution)
    assert g.height % 8 == 0 and g.width % 8 == 0
    assert max(g.height, g.width) == resolution
    lo, hi = np.array(spec.goal_low), np.array(spec.goal_high)
    # covers the goal bounds, padded by less than 8 pixels, symmetrically, on the smaller side only
    xmin, xmax, ymin, ymax = g.extent
    assert xmin <= lo[0] + 1e-9 and xmax >= hi[0] - 1e-9 and ymin <= lo[1] + 1e-9 and ymax >= hi[1] - 1e-9
    pad_x, pad_y = lo[0] - xmin, lo[1] - ymin
    assert pad_x == pytest.approx(xmax - hi[0]) and pad_y == pytest.approx(ymax - hi[1])
    assert min(pad_x, pad_y) == pytest.approx(0.0, abs=1e-9)
    assert max(pad_x, pad_y) < 8 * g.pixel_size
    # square pixels: the same world size per pixel along both axes
    assert (xmax - xmin) / g.width == pytest.approx((ymax - ymin) / g.height)


def test_non_square_n_maze_keeps_aspect():
    g = PixelGeometry.from_maze(MAZES["PointNMaze"])  # 12 x 20 world units
    assert g.shape == (64, 40)
    assert g.pixel_size == pytest.approx(20 / 64)
    assert g.extent == pytest.approx((-2.25, 10.25, -2.0, 18.0))
    assert PixelGeometry.from_maze(MAZES["PointUMaze"]).shape == (64, 64)
    assert PixelGeometry.from_maze(large_maze()).shape == (48, 64)


def test_pixels_per_unit():
    g = PixelGeometry.from_maze(MAZES["PointUMaze"], pixels_per_unit=25)  # the reference's raster
    assert g.pixel_size == pytest.approx(0.04) and g.shape == (304, 304)


@pytest.mark.parametrize("bad", [60, 0, -8, 7.5])
def test_bad_resolution_raises(bad):
    with pytest.raises(ValueError, match="multiple of 8"):
        PixelGeometry.from_maze(MAZES["PointUMaze"], resolution=bad)
    with pytest.raises(ValueError, match="pixels_per_unit"):
        PixelGeometry.from_maze(MAZES["PointUMaze"], pixels_per_unit=0)


@pytest.mark.parametrize("spec", ALL_SPECS, ids=lambda s: s.name)
def test_inverse_at_pixel_centres(spec):
    g = PixelGeometry.from_maze(spec)
    rows, cols = torch.meshgrid(torch.arange(g.height), torch.arange(g.width), indexing="ij")
    centres_px = torch.stack((rows, cols), -1).double() + 0.5
    world = g.pixel_to_coord(centres_px)
    torch.testing.assert_close(world, g.pixel_centers(dtype=torch.float64))
    torch.testing.assert_close(g.coord_to_pixel(world), centres_px)
    idx, inside = g.pixel_index(world)
    assert inside.all() and torch.equal(idx, torch.stack((rows, cols), -1))


def test_row_zero_is_top_and_round_trip_any_batch_shape():
    g = PixelGeometry.from_maze(MAZES["PointSpiralMaze"])
    top_left = g.coord_to_pixel(torch.tensor([g.x_min + 1e-3, g.y_max - 1e-3]))
    assert torch.floor(top_left).tolist() == [0.0, 0.0]
    bottom_right = g.coord_to_pixel(torch.tensor([g.x_max - 1e-3, g.y_min + 1e-3]))
    assert torch.floor(bottom_right).tolist() == [g.height - 1, g.width - 1]
    xy = torch.rand(2, 3, 5, 2, dtype=torch.float64) * 20 - 10
    px = coord_to_pixel(xy, g)
    assert px.shape == (2, 3, 5, 2)
    torch.testing.assert_close(pixel_to_coord(px, g), xy)
    assert CoordToPixel is coord_to_pixel and PixelToCoord is pixel_to_coord
    # float32 stays float32
    assert g.coord_to_pixel(xy.float()).dtype == torch.float32
    _, inside = g.pixel_index(torch.tensor([[g.x_min - 0.01, 0.0], [0.0, g.y_max + 0.01], [0.0, 0.0]]))
    assert inside.tolist() == [False, False, True]


@pytest.mark.parametrize("spec", ALL_SPECS, ids=lambda s: s.name)
def test_free_mask(spec):
    g = PixelGeometry.from_maze(spec)
    free = g.free_mask(spec)
    assert free.shape == g.shape and free.dtype == torch.bool
    expected = spec.is_free(g.pixel_centers(dtype=torch.float64).numpy())
    assert np.array_equal(free.numpy(), expected)
    assert 0 < free.float().mean() < 1
    # the start and the goal lie on free pixels
    for pt in (spec.start, spec.goal):
        (r, c), _ = g.pixel_index(torch.tensor(pt, dtype=torch.float64))
        assert free[r, c]


def test_u_maze_wall_pixels():
    spec = MAZES["PointUMaze"]
    g = PixelGeometry.from_maze(spec)
    free = g.free_mask(spec)
    (r, c), _ = g.pixel_index(torch.tensor([2.0, 4.0]))  # middle of the U's wall (cell row 2, col 1)
    assert not free[r, c]


def test_geometry_validates_fields():
    with pytest.raises(ValueError, match="height must be a positive int, got 0"):
        PixelGeometry(height=0, width=8, pixel_size=1.0, x_min=0.0, y_max=0.0)
    with pytest.raises(ValueError, match="pixel_size must be a positive finite float, got -1.0"):
        PixelGeometry(height=8, width=8, pixel_size=-1.0, x_min=0.0, y_max=0.0)


def test_points_on_the_closed_image_edge_are_inside():
    g = PixelGeometry.from_maze(MAZES["PointUMaze"])
    idx, inside = g.pixel_index(torch.tensor([[10.0, -2.0], [-2.0, 10.0], [10.001, 0.0]]))
    assert inside.tolist() == [True, True, False]
    assert idx[0].tolist() == [g.height - 1, g.width - 1] and idx[1].tolist() == [0, 0]
