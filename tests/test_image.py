import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from pidcrl.geometry import PixelGeometry
from pidcrl.image import (
    MARKER_THRESHOLD,
    NON_WHITE_THRESHOLD,
    MarkerStatus,
    brush_strokes,
    disc_kernel,
    distance_to_drawing,
    draw_goal,
    draw_heatmap,
    make_masks,
    non_white,
    recover_markers,
    to_uint8,
    trajectory_image,
)
from pidcrl.mazes import MAZES, MazeSpec


def large_maze() -> MazeSpec:
    from gymnasium_robotics.envs.maze.maps import LARGE_MAZE

    return MazeSpec.from_maze_map(LARGE_MAZE, name="Large")


ALL_SPECS = [MAZES[n] for n in sorted(MAZES)] + [large_maze()]
U = MAZES["PointUMaze"]
GU = PixelGeometry.from_maze(U)


def random_walks(spec: MazeSpec, n: int, T: int, seed: int = 0) -> torch.Tensor:
    """Walks ``[n, T, 2]`` from the start, kept in free space by rejecting moves into walls."""
    rng = np.random.default_rng(seed)
    pos = np.tile(np.asarray(spec.start, dtype=np.float64), (n, 1))
    out = [pos.copy()]
    for _ in range(T - 1):
        new = pos + rng.normal(0, 0.6, pos.shape)
        ok = spec.is_free(new) & spec.in_bounds(new)
        pos = np.where(ok[:, None], new, pos)
        out.append(pos.copy())
    return torch.tensor(np.stack(out, 1), dtype=torch.float32)


def free_points(spec: MazeSpec, n: int, seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    lo, hi = np.array(spec.goal_low), np.array(spec.goal_high)
    pts = rng.uniform(lo, hi, size=(4 * n, 2))
    pts = pts[spec.is_free(pts)][:n]
    corners = np.array([lo, hi, [lo[0], hi[1]], [hi[0], lo[1]]])  # the goal-bound corners, if free
    pts = np.concatenate([pts, corners[spec.is_free(corners)]])
    return torch.tensor(pts, dtype=torch.float32)


# ------------------------------------------------------------------------- heatmaps
def test_heatmap_colours_white_unvisited_darkest_most_visited():
    T = 50
    pos = torch.zeros(T, 2)
    pos[:10] = torch.tensor([5.0, 0.0])  # 10 visits far from the origin, 40 at the origin
    img = draw_heatmap(pos, GU)
    assert img.shape == (3, 64, 64) and img.dtype == torch.float32
    assert img.min() >= -1 and img.max() <= 1
    assert torch.all(img[0] == 1.0), "red channel is always +1"
    assert torch.equal(img[1], img[2])
    (r0, c0), _ = GU.pixel_index(torch.tensor([0.0, 0.0]))
    (r1, c1), _ = GU.pixel_index(torch.tensor([5.0, 0.0]))
    assert img[:, r0, c0].tolist() == [1.0, -1.0, -1.0]  # darkest red
    assert img[1, r1, c1] == pytest.approx(1 - 2 * 10 / 40)
    drawn = non_white(img)
    assert img[:, ~drawn].eq(1.0).all(), "unvisited pixels are exactly white"
    assert img[1][drawn].min() == img[1].min() == -1.0


def test_heatmap_batch_matches_single_and_valid_mask():
    pos = random_walks(U, 6, 80)
    batch = draw_heatmap(pos.reshape(2, 3, 80, 2), GU)
    assert batch.shape == (2, 3, 3, 64, 64)
    for i in range(6):
        torch.testing.assert_close(batch.reshape(6, 3, 64, 64)[i], draw_heatmap(pos[i], GU))
    valid = torch.arange(80) < 30
    torch.testing.assert_close(draw_heatmap(pos, GU, valid=valid), draw_heatmap(pos[:, :30], GU))
    empty = draw_heatmap(pos, GU, valid=torch.zeros(80, dtype=torch.bool))
    assert empty.eq(1.0).all()


def test_heatmap_footprint_is_a_disc_of_that_diameter():
    img = draw_heatmap(torch.tensor([[4.0, 4.0]]), GU, footprint=1.0)
    drawn = non_white(img)
    centres = GU.pixel_centers()[drawn]
    (r, c), _ = GU.pixel_index(torch.tensor([4.0, 4.0]))
    d = (centres - GU.pixel_centers()[r, c]).norm(dim=-1)
    assert d.max() <= 0.5 + 1e-6 and drawn.sum() > 9
    assert disc_kernel(0.0).sum() == 1
    with pytest.raises(ValueError, match="footprint radius must be finite and >= 0"):
        draw_heatmap(torch.zeros(3, 2), GU, footprint=-1.0)


def test_heatmap_ignores_points_outside_and_non_square_shape():
    spec = MAZES["PointNMaze"]
    g = PixelGeometry.from_maze(spec)
    pos = torch.tensor([[0.0, 0.0], [100.0, 0.0], [float("nan"), 1.0], [0.0, 16.0]])
    img = draw_heatmap(pos, g)
    assert img.shape == (3, 64, 40)
    assert non_white(img).sum() == 2 * non_white(draw_heatmap(pos[:1], g)).sum()
    with pytest.raises(ValueError, match=r"\[..., T, 2\]"):
        draw_heatmap(torch.zeros(5, 3), g)


def test_distance_to_drawing_in_pixels_from_the_nearest_drawn_pixel():
    img = torch.ones(2, 3, *GU.shape)
    img[0, :, 5, 7] = 0.0  # one drawn pixel, centre (5.5, 7.5) in pixel coordinates
    centre = GU.pixel_to_coord(torch.tensor([5.5, 7.5]))
    three_right = GU.pixel_to_coord(torch.tensor([5.5, 10.5]))
    four_down = GU.pixel_to_coord(torch.tensor([9.5, 7.5]))
    points = torch.stack([centre, three_right, four_down])[None].expand(2, 3, 2)
    d = distance_to_drawing(img, points, GU)
    torch.testing.assert_close(d[0], torch.tensor([0.0, 3.0, 4.0]))
    assert torch.isinf(d[1]).all()  # a blank image: nothing drawn
    # a trajectory: zero on its pixels, growing away from it, batch dims kept
    walk = random_walks(U, 1, 40)
    heat = draw_heatmap(walk, GU)
    on = distance_to_drawing(heat, walk[:, ::5], GU)
    assert on.shape == (1, 8) and (on <= 0.5 ** 0.5 + 1e-6).all()
    with pytest.raises(ValueError, match="shape"):
        distance_to_drawing(torch.ones(1, 3, 8, 8), walk[:, :2], GU)


def test_draw_goal_square_is_black_and_sized():
    img = draw_goal(torch.ones(3, 64, 64), torch.tensor([4.0, 4.0]), GU, size=2.0, antialias=False)
    black = (img == -1).all(0)
    side = 2.0 / GU.pixel_size  # 10.67 px -> 10 or 11 centres per axis
    assert black.sum() in (10 * 10, 10 * 11, 11 * 11) and black.sum() == (img < 1).any(0).sum()
    aa = draw_goal(torch.ones(3, 64, 64), torch.tensor([4.0, 4.0]), GU, size=2.0)
    darkness = ((1 - aa.amax(0)) / 2).sum()
    assert darkness == pytest.approx(side**2, rel=1e-4)  # antialiased area = the square's area
    assert (aa == -1).all(0).sum() >= 9 * 9
    # batched goals, broadcast over images; NaN goals draw nothing
    many = draw_goal(torch.ones(2, 3, 64, 64), torch.tensor([[0.0, 0.0], [float("nan"), 0.0]]), GU)
    assert (many[0] < 1).any() and many[1].eq(1).all()
    with pytest.raises(ValueError, match=r"\[..., 3, 64, 64\]"):
        draw_goal(torch.ones(3, 32, 32), torch.zeros(2), GU)


def test_to_uint8():
    img = trajectory_image(random_walks(U, 1, 30)[0], GU, goal=torch.tensor([8.0, 8.0]))
    u8 = to_uint8(img)
    assert u8.shape == (64, 64, 3) and u8.dtype == np.uint8 and u8.max() == 255 and u8.min() == 0


# -------------------------------------------------------------------- round trip
@pytest.mark.parametrize("spec", ALL_SPECS, ids=lambda s: s.name)
def test_marker_round_trip_seeded_sweep(spec):
    """Acceptance: draw the marker (blank and on a trajectory heatmap), recover it, error <= half a pixel."""
    g = PixelGeometry.from_maze(spec)
    goals = free_points(spec, 300, seed=1)
    n = len(goals)
    blank = torch.ones(n, 3, *g.shape)
    walks = random_walks(spec, n, 60, seed=2)
    for background in (blank, draw_heatmap(walks, g)):
        img = draw_goal(background, goals, g)
        rec, valid, status = recover_markers(img, g, spec)
        assert not torch.isin(status, torch.tensor([MarkerStatus.NO_MARKER, MarkerStatus.SEVERAL_MARKERS])).any()
        err = (rec - goals).norm(dim=-1)
        assert err.max() <= g.pixel_size / 2 + 1e-6, f"max error {err.max():.4f} > half a pixel {g.pixel_size / 2}"
        # a goal more than half a pixel away from every wall reads back as OK
        far = torch.as_tensor(spec.is_free(goals.double().numpy(), margin=g.pixel_size / 2))
        assert valid[far].all() and (status[far] == MarkerStatus.OK).all()


@pytest.mark.parametrize("spec", ALL_SPECS, ids=lambda s: s.name)
def test_binary_marker_round_trip_within_half_pixel_per_axis(spec):
    g = PixelGeometry.from_maze(spec)
    goals = free_points(spec, 300, seed=3)
    img = draw_goal(torch.ones(len(goals), 3, *g.shape), goals, g, antialias=False)
    rec, _, status = recover_markers(img, g, spec)
    assert (status != MarkerStatus.NO_MARKER).all()
    assert (rec - goals).abs().max() <= g.pixel_size / 2 + 1e-6


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    maze=st.sampled_from(range(len(ALL_SPECS))),
    u=st.floats(0, 1),
    v=st.floats(0, 1),
)
def test_marker_round_trip_hypothesis(maze, u, v):
    spec = ALL_SPECS[maze]
    g = PixelGeometry.from_maze(spec)
    lo, hi = np.array(spec.goal_low), np.array(spec.goal_high)
    goal = lo + np.array([u, v]) * (hi - lo)
    assume(spec.is_free(goal[None])[0])  # a goal in a wall is refused elsewhere (test_recovery_reasons)
    goal_t = torch.tensor(goal, dtype=torch.float32)
    rec, _, status = recover_markers(draw_goal(torch.ones(3, *g.shape), goal_t, g), g, spec)
    assert status.ndim == 0 and int(status) not in (MarkerStatus.NO_MARKER, MarkerStatus.SEVERAL_MARKERS)
    assert float((rec - goal_t).norm()) <= g.pixel_size / 2 + 1e-6


# ------------------------------------------------------------------- recovery reasons
def test_recovery_reasons():
    spec, g = U, GU
    walk = draw_heatmap(random_walks(spec, 1, 100)[0], g)
    ok = draw_goal(walk, torch.tensor([8.0, 8.0]), g)
    two = draw_goal(ok, torch.tensor([0.0, 0.0]), g)
    wall = draw_goal(walk, torch.tensor([2.0, 4.0]), g)  # middle of the U's inner wall
    imgs = torch.stack([torch.ones(3, 64, 64), walk, ok, two, wall])
    goals, valid, status = recover_markers(imgs, g, spec)
    assert status.tolist() == [
        MarkerStatus.NO_MARKER,
        MarkerStatus.NO_MARKER,  # dark red trajectory is not a marker
        MarkerStatus.OK,
        MarkerStatus.SEVERAL_MARKERS,
        MarkerStatus.IN_WALL,
    ]
    assert valid.tolist() == [False, False, True, False, False]
    assert torch.isnan(goals[[0, 1, 3]]).all()
    torch.testing.assert_close(goals[2], torch.tensor([8.0, 8.0]), atol=g.pixel_size / 2, rtol=0)
    torch.testing.assert_close(goals[4], torch.tensor([2.0, 4.0]), atol=g.pixel_size / 2, rtol=0)
    # several markers allowed: the largest one wins
    big_small = draw_goal(draw_goal(walk, torch.tensor([8.0, 8.0]), g, size=3.0), torch.tensor([0.0, 0.0]), g, size=1.0)
    goal, valid, status = recover_markers(big_small, g, spec, max_blobs=2, marker_size=None)
    assert status == MarkerStatus.OK and float((goal - torch.tensor([8.0, 8.0])).norm()) < g.pixel_size / 2
    # tiny noise specks are ignored with min_blob_pixels
    speck = ok.clone()
    speck[:, 5, 5] = -1.0
    assert recover_markers(speck, g, spec)[2] == MarkerStatus.SEVERAL_MARKERS
    assert recover_markers(speck, g, spec, min_blob_pixels=2)[2] == MarkerStatus.OK


def test_recovery_out_of_bounds_in_padding():
    spec = MAZES["PointNMaze"]
    g = PixelGeometry.from_maze(spec)  # x padded to [-2.25, 10.25]; bounds are [-2, 10]
    goal = torch.tensor([-2.15, 8.0])
    rec, valid, status = recover_markers(draw_goal(torch.ones(3, *g.shape), goal, g), g, spec)
    assert status == MarkerStatus.OUT_OF_BOUNDS and not valid
    assert float((rec - goal).norm()) <= g.pixel_size / 2


def test_recovery_batch_shapes_and_bounded_iterations():
    goals = free_points(U, 6, seed=4).reshape(-1, 2)[:6].reshape(2, 3, 2)
    img = draw_goal(torch.ones(2, 3, 3, 64, 64), goals, GU)
    rec, valid, status = recover_markers(img, GU, U)
    assert rec.shape == (2, 3, 2) and valid.shape == (2, 3) and status.dtype == torch.int64
    # a single propagation round cannot merge a big marker: it reads as several, never loops forever
    assert (recover_markers(img, GU, U, max_iters=1)[2] == MarkerStatus.SEVERAL_MARKERS).all()


def test_thresholds_separate_drawing_classes():
    darkest_red = torch.tensor([1.0, -1.0, -1.0])
    palest = torch.tensor([1.0, 1 - 2 / 10000, 1 - 2 / 10000])
    black = -torch.ones(3)
    assert darkest_red.max() >= MARKER_THRESHOLD and black.max() < MARKER_THRESHOLD
    assert palest.min() < NON_WHITE_THRESHOLD and torch.ones(3).min() >= NON_WHITE_THRESHOLD


# ------------------------------------------------------------------------- masks
def heatmaps_with_goals(n=4):
    walks = random_walks(U, n, 100, seed=5)
    return draw_goal(draw_heatmap(walks, GU), free_points(U, n, seed=6)[:n], GU)


def test_masks_cover_the_whole_path_and_marker():
    imgs = heatmaps_with_goals()
    masks = make_masks(imgs, GU, k=8, generator=torch.Generator().manual_seed(0), dilate=1)
    assert masks.shape == (4, 8, 1, 64, 64) and masks.dtype == torch.bool
    drawn = non_white(imgs)[:, None, None]  # trajectory and marker
    assert masks[drawn.expand_as(masks)].all()
    # dilation: every masked-by-path pixel is within one pixel (Chebyshev) of the drawing
    no_random = make_masks(imgs, GU, k=2, generator=torch.Generator().manual_seed(0), random_fraction=0.0, dilate=1)
    grown = torch.nn.functional.max_pool2d(drawn[:, 0].float(), 3, 1, 1).bool()
    assert torch.equal(no_random, grown[:, None].expand_as(no_random))
    assert torch.equal(make_masks(imgs, GU, k=1, generator=torch.Generator(), random_fraction=0.0, dilate=0)[:, 0],
                       drawn[:, 0])


def test_k_masks_differ_and_seed_reproduces():
    imgs = heatmaps_with_goals(2)
    kw = dict(k=8, random_fraction=0.1, box_prob=0.5, stroke_prob=0.5)
    a = make_masks(imgs, GU, generator=torch.Generator().manual_seed(7), **kw)
    b = make_masks(imgs, GU, generator=torch.Generator().manual_seed(7), **kw)
    c = make_masks(imgs, GU, generator=torch.Generator().manual_seed(8), **kw)
    assert torch.equal(a, b) and not torch.equal(a, c)
    flat = a.reshape(2, 8, -1)
    for i in range(8):
        for j in range(i + 1, 8):
            assert not torch.equal(flat[0, i], flat[0, j])
    assert not torch.equal(flat[0], flat[1])
    frac = make_masks(torch.ones(3, 64, 64), GU, k=64, generator=torch.Generator().manual_seed(0)).float().mean()
    assert frac == pytest.approx(0.05, abs=0.01)


def test_boxes_and_strokes_scale_with_the_image():
    gen = torch.Generator().manual_seed(0)
    blank = torch.ones(3, 64, 64)
    boxes = make_masks(blank, GU, k=32, generator=gen, random_fraction=0.0, box_prob=1.0, box_size=(0.15, 0.5))
    assert boxes.shape == (32, 1, 64, 64)
    area = boxes.float().mean((-3, -2, -1))
    assert (area >= 0.15**2 * 0.7).all() and (area <= 0.5**2 * 1.3).all()
    small = PixelGeometry.from_maze(U, resolution=32)
    boxes32 = make_masks(torch.ones(3, 32, 32), small, k=32, generator=torch.Generator().manual_seed(0),
                         random_fraction=0.0, box_prob=1.0)
    assert boxes32.float().mean() == pytest.approx(boxes.float().mean(), rel=0.25)
    strokes = make_masks(blank, GU, k=16, generator=gen, random_fraction=0.0, stroke_prob=1.0)
    sa = strokes.float().mean((-3, -2, -1))
    assert (sa > 0.02).all() and (sa < 0.6).all() and 0.05 < sa.mean() < 0.4
    none = make_masks(blank, GU, k=4, generator=gen, random_fraction=0.0, box_prob=0.0, stroke_prob=0.0)
    assert not none.any()


def test_brush_strokes_hold_their_cover_range_and_reproduce():
    for shape in [(32, 32), (24, 32), (64, 64)]:
        masks = brush_strokes(128, shape, generator=torch.Generator().manual_seed(0))
        cover = masks.float().mean((-2, -1))
        assert masks.shape == (128, *shape) and masks.dtype == torch.bool
        assert (cover >= 0.15).all() and (cover <= 0.5).all()
        assert torch.equal(masks, brush_strokes(128, shape, generator=torch.Generator().manual_seed(0)))
        assert not torch.equal(masks, brush_strokes(128, shape, generator=torch.Generator().manual_seed(1)))
    narrow = brush_strokes(64, (32, 32), generator=torch.Generator().manual_seed(0), cover=(0.2, 0.3))
    c = narrow.float().mean((-2, -1))
    assert (c >= 0.2).all() and (c <= 0.3).all()
    # without the redraw rule some masks fall outside 15-50 %: the rule is what holds the range
    raw = brush_strokes(128, (32, 32), generator=torch.Generator().manual_seed(0), cover=(0.0, 1.0))
    rc = raw.float().mean((-2, -1))
    assert ((rc < 0.15) | (rc > 0.5)).any()


def test_brush_strokes_mean_the_same_at_any_resolution():
    covers = [brush_strokes(256, (n, n), generator=torch.Generator().manual_seed(0), cover=(0.0, 1.0)).float().mean().item()
              for n in (32, 64)]
    assert covers[0] == pytest.approx(covers[1], rel=0.15)
    # one straight stroke of width w (a fraction of the side) across the image: about w * side pixels wide
    one = brush_strokes(64, (64, 64), generator=torch.Generator().manual_seed(0), strokes=(1, 1), segments=(1, 1),
                        thickness=(0.0625, 0.0625), cover=(0.0, 1.0))
    widest = one.sum(-1).float().amax()  # pixels of a row crossed by the stroke (>= its width)
    assert widest >= 4


def test_strokes_run_off_the_image_and_are_clipped():
    # segments far longer than the image: a stroke crosses it and leaves it
    masks = brush_strokes(64, (32, 32), generator=torch.Generator().manual_seed(0), strokes=(1, 1), segments=(1, 1),
                          cover=(0.0, 1.0))
    touches_border = masks[:, 0].any(-1) | masks[:, -1].any(-1) | masks[:, :, 0].any(-1) | masks[:, :, -1].any(-1)
    assert touches_border.all()


def test_reference_masks_hold_the_path_and_strokes_beyond_it():
    imgs = heatmaps_with_goals()
    kw = dict(random_fraction=0.0, dilate=0, stroke_prob=1.0, strokes=(4, 8), stroke_segments=(1, 5),
              stroke_length=(1.5625, 2.34375), stroke_width=(0.03125, 0.0625), stroke_cover=(0.15, 0.5))
    masks = make_masks(imgs, GU, k=8, generator=torch.Generator().manual_seed(0), **kw)
    drawn = non_white(imgs)[:, None, None].expand_as(masks)
    assert masks[drawn].all()
    off_path = (masks & ~drawn).float().mean((-3, -2, -1))
    assert (off_path > 0.05).all()  # strokes reach where the agent has not been


def test_mask_errors():
    with pytest.raises(TypeError, match="generator"):
        make_masks(torch.ones(3, 64, 64), GU, generator=None)
    with pytest.raises(ValueError, match="random_fraction"):
        make_masks(torch.ones(3, 64, 64), GU, generator=torch.Generator(), random_fraction=2.0)
    with pytest.raises(ValueError, match="box_size"):
        make_masks(torch.ones(3, 64, 64), GU, generator=torch.Generator(), box_prob=0.5, box_size=(0.6, 0.2))


# ------------------------------------------------------------------------ plotting
def test_plot_maze_uses_the_geometry_extent(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pidcrl.plotting import plot_maze, save_maze_figure

    spec = MAZES["PointNMaze"]
    g = PixelGeometry.from_maze(spec)
    img = trajectory_image(random_walks(spec, 1, 50)[0], g, goal=torch.tensor(spec.goal))
    fig, ax = plt.subplots()
    plot_maze(ax, spec, heatmap=img, geometry=g, mask=torch.zeros(1, *g.shape, dtype=torch.bool), goals=[spec.goal])
    assert tuple(ax.images[0].get_extent()) == pytest.approx(g.extent)
    assert tuple(ax.images[-1].get_extent()) == pytest.approx(spec.extent)  # walls
    plt.close(fig)
    out = save_maze_figure(tmp_path / "n.png", spec, heatmap=img)
    assert out.exists() and out.stat().st_size > 1000
    with pytest.raises(ValueError, match="geometry"):
        plot_maze(plt.subplots()[1], spec, heatmap=img, geometry=PixelGeometry.from_maze(spec, resolution=32))
    plt.close("all")
