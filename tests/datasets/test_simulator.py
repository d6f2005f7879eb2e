"""The simulator: worlds, exact ray casting, wander, odometry, simulate()."""

from __future__ import annotations

import math

import numpy as np
import pytest
from PIL import Image

from slam_ogm.core.errors import UserError
from slam_ogm.core.grid import GridSpec
from slam_ogm.sim.simulator import (
    LaserConfig,
    OdometryNoise,
    WanderConfig,
    cast_scans,
    simulate,
    simulate_odometry,
    simulate_scan,
    wander,
)
from slam_ogm.sim.worlds import World, label_regions, load_world, stage_world_path
from tests.data import require_data

# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------

def box_room(w_px=200, h_px=100, size=(10.0, 8.0), wall_px=5) -> World:
    """A rectangular room whose inner wall faces lie on pixel edges."""
    occ = np.zeros((h_px, w_px), dtype=bool)
    occ[:wall_px] = occ[-wall_px:] = True
    occ[:, :wall_px] = occ[:, -wall_px:] = True
    return World(occ, size, "box")


def box_range(world: World, wall_px: int, x: float, y: float, angles: np.ndarray) -> np.ndarray:
    """Analytic distance from inside the box room to its inner wall faces."""
    mx, my = world.pixel_size
    h, w = world.shape
    xlo, xhi, ylo, yhi = wall_px * mx, (w - wall_px) * mx, wall_px * my, (h - wall_px) * my
    dx, dy = np.cos(angles), np.sin(angles)
    with np.errstate(divide="ignore"):
        tx = np.where(dx > 0, (xhi - x) / dx, np.where(dx < 0, (xlo - x) / dx, np.inf))
        ty = np.where(dy > 0, (yhi - y) / dy, np.where(dy < 0, (ylo - y) / dy, np.inf))
    return np.minimum(tx, ty)


def min_obstacle_distance(world: World, xy: np.ndarray) -> np.ndarray:
    """Distance from each point to the nearest occupied pixel rectangle or the world edge (brute force)."""
    mx, my = world.pixel_size
    h, w = world.shape
    up = world.occupied[::-1]
    reach = 1.0
    out = np.minimum.reduce([xy[:, 0], xy[:, 1], w * mx - xy[:, 0], h * my - xy[:, 1]])
    for k, (x, y) in enumerate(xy):
        j0, j1 = max(int((x - reach) / mx), 0), min(int((x + reach) / mx) + 1, w)
        i0, i1 = max(int((y - reach) / my), 0), min(int((y + reach) / my) + 1, h)
        ii, jj = np.nonzero(up[i0:i1, j0:j1])
        if len(ii):
            ii, jj = ii + i0, jj + j0
            ddx = np.maximum.reduce([jj * mx - x, np.zeros(len(jj)), x - (jj + 1) * mx])
            ddy = np.maximum.reduce([ii * my - y, np.zeros(len(ii)), y - (ii + 1) * my])
            out[k] = min(out[k], float(np.sqrt(ddx ** 2 + ddy ** 2).min()))
    return out


def raster_reference(world: World, grid: GridSpec) -> np.ndarray:
    """Cell-by-cell rasterisation (slow, for small cases only)."""
    mx, my = world.pixel_size
    h, w = world.shape
    up = world.occupied[::-1]
    ny, nx = grid.shape
    out = np.zeros((ny, nx), dtype=bool)
    for iy in range(ny):
        for ix in range(nx):
            x0 = grid.origin[0] + ix * grid.resolution
            y0 = grid.origin[1] + iy * grid.resolution
            x1, y1 = x0 + grid.resolution, y0 + grid.resolution
            if world.outside_occupied and (x0 < -1e-12 or y0 < -1e-12 or x1 > w * mx + 1e-12 or y1 > h * my + 1e-12):
                out[iy, ix] = True
                continue
            for i in range(h):
                for j in range(w):
                    overlap_x = min(x1, (j + 1) * mx) - max(x0, j * mx)
                    overlap_y = min(y1, (i + 1) * my) - max(y0, i * my)
                    if up[i, j] and overlap_x > 1e-9 and overlap_y > 1e-9:
                        out[iy, ix] = True
    return out


# ----------------------------------------------------------------------------------------------
# ray casting
# ----------------------------------------------------------------------------------------------

def test_box_room_ranges_are_exact_with_anisotropic_pixels():
    world = box_room()
    assert world.pixel_size == pytest.approx((0.05, 0.08))
    laser = LaserConfig(n_beams=361, fov=2 * math.pi, max_range=20.0)
    for x, y, th in [(3.1, 2.2, 0.3), (0.9, 7.0, -2.0), (5.0, 4.0, 0.0)]:
        r = simulate_scan(world, (x, y, th), laser)
        expected = box_range(world, 5, x, y, th + laser.angles)
        np.testing.assert_allclose(r, expected, atol=1e-5)


def test_circular_room_ranges_within_a_pixel():
    n, side, radius = 400, 10.0, 4.0
    px = side / n
    c = (np.arange(n) + 0.5) * px
    xx, yy = np.meshgrid(c, c[::-1])
    world = World(np.hypot(xx - 5.0, yy - 5.0) >= radius, (side, side), "circle")
    laser = LaserConfig(n_beams=720, fov=2 * math.pi, max_range=10.0)
    ox, oy, th = 5.7, 4.4, 0.4
    r = simulate_scan(world, (ox, oy, th), laser).astype(np.float64)
    a = th + laser.angles
    dx, dy = np.cos(a), np.sin(a)
    b = dx * (ox - 5.0) + dy * (oy - 5.0)
    cc = (ox - 5.0) ** 2 + (oy - 5.0) ** 2 - radius ** 2
    expected = -b + np.sqrt(b * b - cc)
    err = np.abs(r - expected)
    assert err.max() < math.hypot(px, px)
    assert err.mean() < px


def test_open_world_gives_no_returns():
    world = World(np.zeros((100, 100), dtype=bool), (10.0, 10.0), "open", outside_occupied=False)
    laser = LaserConfig(max_range=4.0)
    poses = np.array([[5.0, 5.0, 0.0], [5.0, 5.0, 1.0], [1.0, 1.0, 2.0]])
    r = cast_scans(world, poses, laser)
    assert np.all(r == laser.max_range)
    scans = simulate(world, seconds=2.0, seed=0, laser=laser, progress=False)
    assert scans.hit.sum() == 0 and np.all(scans.ranges == laser.max_range)


def test_solid_outside_is_a_wall_and_max_range_is_respected():
    world = World(np.zeros((100, 100), dtype=bool), (10.0, 10.0), "walled")
    r = simulate_scan(world, (5.0, 5.0, 0.0), LaserConfig(n_beams=1, max_range=8.0))
    assert r[0] == pytest.approx(5.0, abs=1e-6)
    far = simulate_scan(world, (1.0, 5.0, 0.0), LaserConfig(n_beams=1, max_range=8.0))
    assert far[0] == 8.0
    # A wall just inside max_range must stay a hit in float32.
    just = simulate_scan(world, (10.0 - 7.9999999, 5.0, 0.0), LaserConfig(n_beams=1, max_range=8.0))
    assert just[0] < 8.0


def test_ray_entering_from_outside_a_free_outside_world():
    occ = np.zeros((100, 100), dtype=bool)
    occ[:, 30:] = True                                   # obstacle from x = 3 m
    world = World(occ, (10.0, 10.0), "wall", outside_occupied=False)
    r = simulate_scan(world, (-2.0, 5.0, 0.0), LaserConfig(n_beams=1, max_range=8.0))
    assert r[0] == pytest.approx(5.0, abs=1e-6)
    inside_wall = simulate_scan(world, (5.0, 5.0, 0.0), LaserConfig(n_beams=1))
    assert inside_wall[0] == 0.0


def test_range_noise_statistics_and_clipping():
    world = box_room()
    sigma = 0.05
    laser = LaserConfig(n_beams=181, max_range=8.0, noise_sigma=sigma)
    pose = np.array([5.0, 4.0, 0.2])
    clean = cast_scans(world, np.tile(pose, (200, 1)), LaserConfig(n_beams=181, max_range=8.0))
    from slam_ogm.sim.simulator import finish_ranges
    noisy = finish_ranges(clean, laser, np.random.default_rng(3)).astype(np.float64)
    hit = clean < laser.max_range
    res = (noisy - clean)[hit]
    assert abs(res.mean()) < 4 * sigma / math.sqrt(res.size)
    assert res.std() == pytest.approx(sigma, rel=0.05)
    assert np.all(noisy[~hit] == laser.max_range)
    # Near a wall and near max range the noise must not make ranges negative or turn hits into no-returns.
    near = np.array([[0.01, 0.3, 7.99, 8.0]] * 500)
    out = finish_ranges(near, LaserConfig(max_range=8.0, noise_sigma=0.5), np.random.default_rng(0))
    assert out.min() >= 0.0
    assert np.all(out[:, :3] < 8.0) and np.all(out[:, 3] == 8.0)
    again = finish_ranges(clean, laser, np.random.default_rng(3))
    np.testing.assert_array_equal(again, noisy.astype(np.float32))


# ----------------------------------------------------------------------------------------------
# wander, odometry, simulate
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["cave", "office"])
def test_wander_never_enters_walls_and_explores(name):
    world = load_world(name)
    cfg = WanderConfig()
    poses = wander(world, seconds=120.0, seed=5, config=cfg)
    assert poses.shape == (1500, 3)
    dist = min_obstacle_distance(world, poses[:, :2])
    assert dist.min() >= cfg.robot_radius - 1e-9
    path = np.hypot(*np.diff(poses[:, :2], axis=0).T).sum()
    assert path > 0.5 * cfg.cruise_speed * 120.0
    extent = poses[:, :2].max(axis=0) - poses[:, :2].min(axis=0)
    assert extent.max() > 3.0
    assert np.all(np.abs(poses[:, 2]) <= math.pi)


def test_simulate_same_seed_same_output_and_paper_size():
    a = simulate("cave", seconds=120.0, seed=11, laser=LaserConfig(noise_sigma=0.01), progress=False)
    b = simulate("cave", seconds=120.0, seed=11, laser=LaserConfig(noise_sigma=0.01), progress=False)
    c = simulate("cave", seconds=120.0, seed=12, laser=LaserConfig(noise_sigma=0.01), progress=False)
    assert a.ranges.shape == (1500, 181) and a.valid.size == 271_500
    for attr in ("poses", "ranges", "odometry", "truth", "timestamps"):
        np.testing.assert_array_equal(getattr(a, attr), getattr(b, attr))
    assert not np.array_equal(a.poses, c.poses)
    np.testing.assert_array_equal(a.poses, a.truth)
    np.testing.assert_allclose(a.odometry[0], a.truth[0])
    assert a.timestamps[1] - a.timestamps[0] == pytest.approx(1 / 12.5)
    assert a.n_dropped == 0 and 0 < a.hit.mean() < 1
    # Readings agree with a fresh noise-free cast from the true poses.
    clean = cast_scans(load_world("cave"), a.truth[:50])
    hit = clean < 8.0
    assert np.abs(a.ranges[:50][hit] - clean[hit]).max() < 0.1


def test_odometry_without_noise_is_exact_and_with_noise_drifts_as_specified():
    t = np.linspace(0.0, 2 * math.pi, 400)
    truth = np.column_stack([3 * np.cos(t), 2 * np.sin(t), np.arctan2(2 * np.cos(t), -3 * np.sin(t))])
    exact = simulate_odometry(truth, seed=1, trans_noise=0.0, rot_noise_deg_per_m=0.0, rot_noise_frac=0.0)
    np.testing.assert_allclose(exact, truth, atol=1e-9)
    noisy = simulate_odometry(truth, seed=1)
    np.testing.assert_allclose(noisy[0], truth[0])
    assert np.hypot(*(noisy[-1, :2] - truth[-1, :2])) > 1e-3
    # 1 m straight in 20 steps, many seeds: spreads match the per-metre parameters.
    line = np.column_stack([np.linspace(0, 1, 21), np.zeros(21), np.zeros(21)])
    ends = np.array([simulate_odometry(line, seed=s, rot_noise_deg_per_m=2.0, trans_noise=0.05)[-1]
                     for s in range(1500)])
    assert ends[:, 2].std() == pytest.approx(math.radians(2.0), rel=0.1)
    with_no_rot = np.array([simulate_odometry(line, seed=s, rot_noise_deg_per_m=0.0, rot_noise_frac=0.0)[-1, 0]
                            for s in range(1500)])
    assert with_no_rot.std() == pytest.approx(0.05, rel=0.1)
    np.testing.assert_array_equal(simulate_odometry(truth, seed=4), simulate_odometry(truth, seed=4))


def test_bad_simulation_settings_raise_user_errors():
    with pytest.raises(UserError):
        LaserConfig(n_beams=0)
    with pytest.raises(UserError):
        LaserConfig(max_range=-1.0)
    with pytest.raises(UserError):
        WanderConfig(robot_radius=0.0)
    with pytest.raises(UserError):
        OdometryNoise(trans_noise=-0.1)
    with pytest.raises(UserError):
        simulate("office", seconds=0.0)
    full = World(np.ones((10, 10), dtype=bool), (1.0, 1.0), "rock")
    with pytest.raises(UserError, match="no free space"):
        wander(full, seconds=1.0)


# ----------------------------------------------------------------------------------------------
# worlds
# ----------------------------------------------------------------------------------------------

def test_is_occupied_uses_image_rows_top_down():
    occ = np.zeros((4, 6), dtype=bool)
    occ[0, 0] = True            # top-left pixel
    world = World(occ, (6.0, 4.0))
    assert world.is_occupied(0.5, 3.5)
    assert not world.is_occupied(0.5, 0.5)
    got = world.is_occupied(np.array([0.5, 5.5, -1.0, 3.0]), np.array([3.5, 0.5, 1.0, 9.0]))
    np.testing.assert_array_equal(got, [True, False, True, True])


def test_rasterise_known_bitmap():
    occ = np.zeros((4, 4), dtype=bool)
    occ[0, 3] = True            # top-right pixel: world [3, 4) x [3, 4)
    occ[3, 0] = True            # bottom-left pixel: world [0, 1) x [0, 1)
    world = World(occ, (4.0, 4.0))
    coarse = world.rasterise(GridSpec((0.0, 0.0), 2.0, (2, 2)))
    np.testing.assert_array_equal(coarse, [[True, False], [False, True]])
    fine = world.rasterise(GridSpec((0.0, 0.0), 0.5, (8, 8)))
    np.testing.assert_array_equal(fine, np.kron(occ[::-1], np.ones((2, 2), dtype=bool)))
    padded = world.rasterise(GridSpec((-1.0, -1.0), 1.0, (6, 6)))
    assert padded[0].all() and padded[-1].all() and padded[:, 0].all() and padded[:, -1].all()
    np.testing.assert_array_equal(padded[1:-1, 1:-1], occ[::-1])
    world.outside_occupied = False
    assert not world.rasterise(GridSpec((-1.0, -1.0), 1.0, (6, 6)))[0].any()


@pytest.mark.parametrize("origin,res,shape,outside", [((0.13, -0.2), 0.37, (9, 11), True),
                                                      ((-0.3, 0.05), 0.11, (16, 14), False),
                                                      ((0.0, 0.0), 0.1, (16, 12), True)])
def test_rasterise_matches_cell_by_cell_reference(origin, res, shape, outside):
    rng = np.random.default_rng(0)
    world = World(rng.random((8, 6)) < 0.25, (1.2, 1.6), outside_occupied=outside)   # 0.2 m pixels
    grid = GridSpec(origin, res, shape)
    np.testing.assert_array_equal(world.rasterise(grid), raster_reference(world, grid))


def test_load_world_from_png(tmp_path):
    img = np.full((40, 60), 255, dtype=np.uint8)
    img[5:10, 20:30] = 0          # black block
    img[20, :] = 100              # dark grey: obstacle
    img[30, :] = 200              # light grey: free
    path = tmp_path / "map.png"
    Image.fromarray(img, mode="L").save(path)
    world = load_world(path, boundary=False)
    assert world.size == pytest.approx((3.0, 2.0)) and world.name == "map"
    np.testing.assert_array_equal(world.occupied, img < 128)
    sized = load_world(str(path), size=(12.0, 4.0))
    assert sized.pixel_size == pytest.approx((0.2, 0.1))
    rgba = np.zeros((10, 10, 4), dtype=np.uint8)
    rgba[..., 3] = 255
    rgba[:, :5, 3] = 0            # transparent black counts as free
    Image.fromarray(rgba, mode="RGBA").save(tmp_path / "alpha.png")
    w2 = load_world(tmp_path / "alpha.png", boundary=False)
    assert not w2.occupied[:, :5].any() and w2.occupied[:, 5:].all()


def test_load_world_errors(tmp_path):
    with pytest.raises(UserError, match="not found") as e:
        load_world(tmp_path / "nope.png")
    assert "\n" not in str(e.value)
    (tmp_path / "text.png").write_text("not an image\n")
    with pytest.raises(UserError, match="not a readable image") as e:
        load_world(tmp_path / "text.png")
    assert "\n" not in str(e.value)
    Image.fromarray(np.zeros((4, 4), dtype=np.uint8), mode="L").save(tmp_path / "ok.png")
    for bad in [(0.0, 5.0), (5.0, -1.0), (float("nan"), 1.0), (1.0,)]:
        with pytest.raises(UserError, match="size"):
            load_world(tmp_path / "ok.png", size=bad)


@pytest.mark.parametrize("name", ["cave", "office"])
def test_builtin_worlds_are_closed_connected_and_not_trivial(name):
    world = load_world(name)
    occ = world.occupied
    assert occ[0].all() and occ[-1].all() and occ[:, 0].all() and occ[:, -1].all()
    assert 0.05 < occ.mean() < 0.8
    _, free_sizes = label_regions(~occ)
    assert len(free_sizes) == 1
    _, clear_sizes = label_regions(np.ascontiguousarray(world.clearance_mask(WanderConfig().robot_radius)))
    assert len(clear_sizes) == 1 and clear_sizes[0] > 0.3 * free_sizes[0]
    _, rock_sizes = label_regions(occ)
    assert len(rock_sizes) >= 2           # islands or furniture inside the outer wall
    np.testing.assert_array_equal(load_world(name).occupied, occ)


def test_builtin_world_sizes():
    assert load_world("cave").size == (16.0, 16.0)
    assert load_world("office").size == (20.0, 15.0)


def test_stage_cave_loads_with_stage_size():
    path = require_data("stage", "cave.png")
    assert stage_world_path("cave") == path
    world = load_world(path)
    assert world.shape == (500, 500)
    assert world.size == (16.0, 16.0)
    assert world.pixel_size == pytest.approx((0.032, 0.032))
    assert 0.01 < world.occupied.mean() < 0.05
    hospital = stage_world_path("hospital_section")
    if hospital is not None:
        h = load_world(hospital)
        assert h.size == (45.25, 18.45) and h.shape == (443, 1086)
    assert stage_world_path("nonexistent") is None


def test_multiplicative_noise_scales_every_reading_and_no_returns_as_stage_does():
    from slam_ogm.sim.simulator import finish_ranges
    frac = 0.05
    clean = np.tile(np.array([1.0, 4.0, 8.0]), (4000, 1))  # two hits and a no-return at max range 8
    out = finish_ranges(clean, LaserConfig(max_range=8.0, noise_frac=frac), np.random.default_rng(1))
    rel = out.astype(np.float64) / clean - 1.0
    assert rel.std(axis=0) == pytest.approx([frac] * 3, rel=0.06)
    assert np.abs(rel.mean(axis=0)).max() < 4 * frac / math.sqrt(4000)
    # about half the no-returns land below max range and read as (false) returns, as in the paper's logs
    assert 0.4 < np.mean(out[:, 2] < 8.0) < 0.6


def test_additive_and_multiplicative_noise_add_up_to_sigma0_plus_sigma1_r():
    from slam_ogm.sim.simulator import finish_ranges
    clean = np.tile(np.array([1.0, 5.0]), (4000, 1))
    out = finish_ranges(clean, LaserConfig(max_range=8.0, noise_sigma=0.03, noise_frac=0.02), np.random.default_rng(2))
    assert (out - clean).std(axis=0) == pytest.approx([0.03 + 0.02, 0.03 + 0.1], rel=0.06)


def test_pose_noise_perturbs_the_logged_poses_not_the_scans():
    clean = simulate("cave", seconds=4.0, seed=5, progress=False)
    noisy = simulate("cave", seconds=4.0, seed=5, progress=False, pose_noise=(0.02, 0.5))
    np.testing.assert_array_equal(noisy.ranges, clean.ranges)
    np.testing.assert_array_equal(noisy.truth, clean.poses)
    err = noisy.poses - noisy.truth
    err[:, 2] = np.arctan2(np.sin(err[:, 2]), np.cos(err[:, 2]))
    assert err[:, :2].std() == pytest.approx(0.02, rel=0.15)
    assert np.degrees(err[:, 2]).std() == pytest.approx(0.5, rel=0.15)
    with pytest.raises(UserError, match="pose noise"):
        simulate("cave", seconds=1.0, pose_noise=(-0.1, 0.0), progress=False)


def test_bitmap_files_get_stages_boundary_wall(tmp_path):
    path = tmp_path / "open.png"
    Image.fromarray(np.full((20, 30), 255, np.uint8)).save(path)
    world = load_world(path, size=(3.0, 2.0))
    assert world.occupied[0].all() and world.occupied[-1].all() and world.occupied[:, 0].all()
    assert not world.occupied[1:-1, 1:-1].any()
    # a beam ends on the wall inside the bitmap, one pixel (0.1 m) before its edge
    r = simulate_scan(world, (1.5, 1.0, 0.0), LaserConfig(n_beams=1, max_range=8.0))
    assert r[0] == pytest.approx(1.4, abs=1e-6)
    assert not load_world(path, size=(3.0, 2.0), boundary=False).occupied.any()
