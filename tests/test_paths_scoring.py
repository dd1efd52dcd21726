"""Path scorer core: swept cells counted once, equal to the brute-force per-cell reference."""
from __future__ import annotations

import numpy as np
import pytest

from common.frames import RobotProfile
from services.path_scorer.candidates import arc_fan, lattice, paper_fan
from services.path_scorer.reference import reference_sums
from services.path_scorer.scoring import check_candidates, choose, score_paths, velocity_ratio
from services.path_scorer.swept import MAX_SPANS_PER_ROW, prefix_sums, swept_density_sums

RES = 0.1
ORIGIN = np.array([-2.0, -1.5])
UNKNOWN = 250.0


def _grid(seed: int, shape=(40, 50)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.choice([0.0, 20.0, 2400.0], size=shape, p=[0.6, 0.3, 0.1]).astype(np.float32)
    d[rng.random(shape) < 0.05] = np.nan  # non-finite cells count as unknown
    return d


def _both(paths, density, width=0.8, length=1.2, n_poses=None):
    fast = swept_density_sums(paths, n_poses, ORIGIN, RES, prefix_sums(density, UNKNOWN), width, length, UNKNOWN)
    ref = reference_sums(paths, n_poses, ORIGIN, RES, density, width, length, UNKNOWN)
    return fast, ref


@pytest.mark.parametrize("seed", range(4))
def test_random_xy_paths_equal_reference_including_self_crossing_and_leaving_the_grid(seed):
    rng = np.random.default_rng(100 + seed)
    density = _grid(seed)
    # random walks that wander in and out of the 5 m x 4 m grid and cross themselves
    steps = rng.normal(scale=0.45, size=(5, 9, 2))
    paths = np.cumsum(steps, axis=1) + rng.uniform([-2, -1.5], [3, 2.5], size=(5, 1, 2))
    (fs, fc), (rs, rc) = _both(paths, density, width=rng.uniform(0.3, 1.0), length=rng.uniform(0.4, 1.5))
    np.testing.assert_array_equal(fc, rc)
    np.testing.assert_allclose(fs, rs, rtol=1e-9, atol=1e-6)


def test_yaw_paths_and_short_n_poses_equal_reference():
    rng = np.random.default_rng(7)
    density = _grid(11)
    xy = np.cumsum(rng.normal(scale=0.3, size=(4, 8, 2)), axis=1) + [0.5, 0.5]
    yaw = rng.uniform(-np.pi, np.pi, size=(4, 8, 1))  # crabbing: yaw unrelated to the direction of travel
    paths = np.concatenate([xy, yaw], axis=2)
    n = np.array([8, 2, 5, 7], np.int32)
    (fs, fc), (rs, rc) = _both(paths, density, n_poses=n)
    np.testing.assert_array_equal(fc, rc)
    np.testing.assert_allclose(fs, rs, rtol=1e-9, atol=1e-6)
    prof = RobotProfile(mass_kg=250.0, width_m=0.8, length_m=1.2)
    sc = score_paths(paths, n, density, ORIGIN, RES, prof)
    np.testing.assert_allclose(sc.alpha, np.exp(-(rs * RES * RES) / 250.0), atol=1e-6)


def test_a_path_that_turns_on_itself_sweeps_each_cell_once():
    density = np.full((40, 50), 20.0, np.float32)
    loop = paper_fan(0.5, 0.0, 0.0, length_m=2 * np.pi * 0.9, n_poses=60, max_curvature=1 / 0.9)[:1]  # full circle
    there_and_back = np.concatenate([loop, loop[:, ::-1]], axis=1)  # same set swept twice
    (fs, fc), (rs, rc) = _both(loop[:, :, :2], density)
    np.testing.assert_array_equal(fc, rc)
    (fs2, fc2), _ = _both(there_and_back[:, :, :2], density)
    assert fc2[0] == fc[0] and fs2[0] == pytest.approx(fs[0])
    assert fs[0] == pytest.approx(20.0 * fc[0])  # every swept cell counted exactly once


def test_cells_outside_the_grid_count_as_unknown():
    density = np.zeros((40, 50), np.float32)
    far = np.array([[[30.0, 30.0], [32.0, 30.5]]])
    (fs, fc), (rs, rc) = _both(far, density)
    assert fc[0] == rc[0] > 0 and fs[0] == pytest.approx(UNKNOWN * fc[0])
    straddle = np.array([[[2.0, 0.0], [4.0, 0.0]]])  # grid ends at x = 3
    (fs, fc), (rs, rc) = _both(straddle, density)
    assert 0 < fs[0] < UNKNOWN * fc[0] and fs[0] == pytest.approx(rs[0])


def test_many_passes_through_one_row_use_the_exact_bitmap_fallback():
    n_pass = MAX_SPANS_PER_ROW + 3
    xs = np.repeat(np.arange(n_pass) * 1.0 - 1.4873, 2)  # off the cell lattice
    ys = np.tile([-1.0113, 1.4871, 1.4871, -1.0113], n_pass // 2 + 1)[: 2 * n_pass]
    zigzag = np.stack([xs, ys], axis=1)[None]  # vertical passes 1 m apart, 0.5 m wide robot
    density = _grid(3, shape=(40, 250))
    (fs, fc), (rs, rc) = _both(zigzag, density, width=0.5, length=0.6)
    np.testing.assert_array_equal(fc, rc)
    np.testing.assert_allclose(fs, rs, rtol=1e-9)


def test_alpha_is_eq7_and_the_largest_alpha_wins_ties_to_the_shorter_path():
    mass = np.array([0.0, 250.0, 25.0])
    np.testing.assert_allclose(velocity_ratio(mass, 250.0), [1.0, np.exp(-1.0), np.exp(-0.1)])
    assert choose(np.array([0.5, 0.9, 0.9]), np.array([1.0, 5.0, 3.0])) == 2
    assert choose(np.array([0.5, 0.9, 0.1]), np.array([1.0, 5.0, 3.0])) == 1


def test_score_paths_on_a_known_obstacle_prefers_the_free_arc():
    density = np.zeros((60, 60), np.float32)
    origin = np.array([-1.0, -3.0])
    density[35:45, 30:36] = 2400.0  # a 0.6 m x 1 m block left of the straight path
    fan = paper_fan(0.0, 0.0, 0.0, length_m=4.0, n_poses=30, max_curvature=0.3)
    sc = score_paths(fan, None, density, origin, RES, RobotProfile())
    assert sc.alpha.shape == (7,) and np.all((sc.alpha > 0) & (sc.alpha <= 1))
    assert sc.alpha[0] < 0.5 and sc.alpha[3] == pytest.approx(1.0) and sc.chosen == 3  # straight, shortest of the free ones
    np.testing.assert_allclose(sc.length_m, 4.0, rtol=1e-3)


def test_bad_candidates_are_explained():
    good = np.zeros((2, 5, 2))
    good[:, :, 0] = np.arange(5)
    assert check_candidates(good, None)[1] is None
    assert "K=0" in check_candidates(np.zeros((0, 5, 2)), None)[1]
    assert "at least 2 poses" in check_candidates(np.zeros((2, 1, 2)), None)[1]
    nan = good.copy()
    nan[1, 2, 1] = np.nan
    assert "non-finite" in check_candidates(nan, None)[1]
    assert "degenerate" in check_candidates(np.zeros((2, 5, 2)), None)[1]
    assert "n_poses[1]=1" in check_candidates(good, np.array([5, 1]))[1]
    with pytest.raises(ValueError, match="non-finite"):
        score_paths(nan, None, np.zeros((4, 4), np.float32), ORIGIN, RES, RobotProfile())


def test_candidate_generators_start_at_the_pose_with_the_asked_length():
    fan = paper_fan(1.0, 2.0, 0.5, length_m=6.0, n_poses=56)
    assert fan.shape == (7, 56, 3)
    np.testing.assert_allclose(fan[:, 0], [[1.0, 2.0, 0.5]] * 7)
    seg = np.linalg.norm(np.diff(fan[:, :, :2], axis=1), axis=2).sum(axis=1)
    np.testing.assert_allclose(seg, 6.0, rtol=1e-3)  # chords of arcs: a hair shorter than the arc
    assert fan[0, -1, 2] > 0.5 > fan[-1, -1, 2]  # first turns left, last right
    straight = arc_fan(0, 0, 0, np.array([0.0]), 5.0, 11)
    np.testing.assert_allclose(straight[0, -1], [5.0, 0.0, 0.0], atol=1e-12)
    lat = lattice(0, 0, 0, 2000, n_poses=56)
    assert lat.shape == (2000, 56, 3) and len(np.unique(np.round(lat[:, -1, :2], 6), axis=0)) == 2000


def test_threaded_scoring_gives_the_same_sums():
    density = _grid(5, shape=(80, 80))
    paths = lattice(0.5, 0.5, 0.2, 300, length_m=3.0, n_poses=20)
    P = prefix_sums(density, UNKNOWN)
    one = swept_density_sums(paths, None, ORIGIN, RES, P, 0.8, 1.2, UNKNOWN, threads=1)
    two = swept_density_sums(paths, None, ORIGIN, RES, P, 0.8, 1.2, UNKNOWN, threads=2)
    np.testing.assert_array_equal(one[0], two[0])
    np.testing.assert_array_equal(one[1], two[1])


@pytest.mark.parametrize("width,length,res", [(0.45, 0.6, 0.05), (2.5, 4.5, 0.2)])  # a lawnmower, a tractor
def test_any_robot_by_its_profile_alone_equals_reference(width, length, res):
    rng = np.random.default_rng(int(width * 100))
    shape = (40, 50)
    density = _grid(9, shape=shape)
    origin = np.array([0.0, 0.0])
    centre = np.array([shape[1], shape[0]]) * res / 2
    paths = np.cumsum(rng.normal(scale=3 * res, size=(3, 10, 2)), axis=1) + centre
    fast = swept_density_sums(paths, None, origin, res, prefix_sums(density, UNKNOWN), width, length, UNKNOWN)
    ref = reference_sums(paths, None, origin, res, density, width, length, UNKNOWN)
    np.testing.assert_array_equal(fast[1], ref[1])
    np.testing.assert_allclose(fast[0], ref[0], rtol=1e-9, atol=1e-6)
    heavy = score_paths(paths, None, density, origin, res, RobotProfile(mass_kg=5000.0, width_m=width, length_m=length))
    light = score_paths(paths, None, density, origin, res, RobotProfile(mass_kg=30.0, width_m=width, length_m=length))
    assert np.all(heavy.alpha >= light.alpha)  # the same swept mass slows a heavier robot less (Eq. 7)


def _post_in_grass():
    """Grass (20 kg/m²) with a 2-cell post on the straight arc 2 m ahead, the rest of the fan through
    taller, heavier vegetation (150 kg/m²) beside it: Eq. 7 alone prefers the straight arc."""
    density = np.full((80, 80), 150.0, np.float32)
    origin = np.array([-1.0, -4.0])
    density[36:44, :] = 20.0   # the straight corridor, 0.8 m wide
    density[40, 30:32] = 2400.0  # the post: x 2.0–2.2 m, y 0.0–0.1 m
    fan = paper_fan(0.0, 0.0, 0.0, length_m=4.0, n_poses=30, max_curvature=0.3)
    return density, origin, fan


def test_the_veto_never_chooses_a_path_through_an_obstacle_whatever_its_alpha():
    density, origin, fan = _post_in_grass()
    plain = score_paths(fan, None, density, origin, RES, RobotProfile())
    assert plain.chosen == 3 and plain.obstacle_cells is None  # 48 kg of post is cheap in Eq. 7
    sc = score_paths(fan, None, density, origin, RES, RobotProfile(), veto_kg_m2=1000.0)
    np.testing.assert_array_equal(sc.alpha, plain.alpha)  # alpha stays Eq. 7's
    assert sc.obstacle_cells[3] == 2 and (sc.obstacle_cells > 0).sum() >= 1
    assert sc.chosen != 3 and sc.obstacle_cells[sc.chosen] == 0
    free = np.flatnonzero(sc.obstacle_cells == 0)
    assert sc.chosen == free[np.argmax(sc.alpha[free])]
    # off again above the post's density
    assert score_paths(fan, None, density, origin, RES, RobotProfile(), veto_kg_m2=2500.0).chosen == 3


def test_the_veto_ignores_the_cells_under_the_robot_and_says_when_nothing_is_free():
    density, origin, fan = _post_in_grass()
    density[40, 10] = 2400.0  # under the robot where it stands (x 0.0–0.1 m)
    sc = score_paths(fan, None, density, origin, RES, RobotProfile(), veto_kg_m2=1000.0)
    assert sc.obstacle_cells[0] == 0 and sc.obstacle_cells[3] == 2  # only the post ahead counts
    density[:, 35:37] = 2400.0  # a wall across every arc, 2.5 m ahead
    sc = score_paths(fan, None, density, origin, RES, RobotProfile(), veto_kg_m2=1000.0)
    assert (sc.obstacle_cells > 0).all() and sc.chosen == -1


def test_choose_skips_blocked_candidates():
    alpha, length = np.array([0.9, 0.8, 0.8, 0.1]), np.array([2.0, 3.0, 2.0, 1.0])
    assert choose(alpha, length) == 0
    assert choose(alpha, length, blocked=np.array([True, False, False, False])) == 2  # tie: the shorter
    assert choose(alpha, length, blocked=np.ones(4, bool)) == -1
