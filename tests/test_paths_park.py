"""The paper's example (docs/design.md §1.7) on the park scenario: a candidate through trees, one into
unobserved space and one over grass get alphas of the order of 0.4 / 0.7 / 0.9 and the grass path
is chosen (Plants 20 kg/m², ¬Plants 2400 kg/m², m_R 250 kg).

The grid is the scenario's truth grid (the paper's map → grid rule on the true geometry) with the
scene description's ``occluded`` region (the LiDAR shadow of the shack seen from the final pose)
set to unknown = m_R read as kg/m², as the pipeline's grid leaves it. The three candidates start at
the final pose and are derived from the scene description: to the nearest trunk; 0.6 m into the
tall grass; round the shack (the cheapest of the scene's via points and two detours) until the
footprint's front pokes into the shadow. Measured (seed 7): trees 0.486, unknown 0.698, grass 0.925
(swept 180.2 / 90.0 / 19.4 kg).
"""
from __future__ import annotations

import numpy as np
import pytest
from matplotlib.path import Path as MPath

from common.config import OBSTACLE_KG_M2, PAPER_CLASSES
from common.frames import PathScores, RobotProfile
from services.path_scorer.pictures import plot_scores
from services.path_scorer.scoring import score_paths

pytest.importorskip("replay.sim.scenarios")


def through(waypoints, n=56) -> np.ndarray:
    """A smooth (Catmull-Rom) path through the waypoints, resampled to n poses evenly by arc length."""
    pts = np.asarray(waypoints, float)
    P = np.vstack([2 * pts[0] - pts[1], pts, 2 * pts[-1] - pts[-2]])
    t = np.linspace(0, 1, 50, endpoint=False)[:, None]
    seg = [0.5 * (2 * P[i] + (P[i + 1] - P[i - 1]) * t + (2 * P[i - 1] - 5 * P[i] + 4 * P[i + 1] - P[i + 2]) * t ** 2
                  + (3 * P[i] - P[i - 1] - 3 * P[i + 1] + P[i + 2]) * t ** 3) for i in range(1, len(P) - 2)]
    c = np.vstack(seg + [pts[-1:]])
    s = np.r_[0, np.cumsum(np.hypot(*np.diff(c, axis=0).T))]
    u = np.linspace(0, s[-1], n)
    return np.c_[np.interp(u, s, c[:, 0]), np.interp(u, s, c[:, 1])]


def entry(poly: MPath, a: np.ndarray, b: np.ndarray, beyond_m: float = 0.0) -> np.ndarray:
    """Where the segment a -> b first enters ``poly``, moved ``beyond_m`` further along it (m)."""
    t = np.linspace(0.0, 1.0, 4001)
    seg = a + (b - a) * t[:, None]
    first = seg[np.argmax(poly.contains_points(seg))]
    u = (b - a) / np.linalg.norm(b - a)
    return first + u * beyond_m


def best_way_into(poly: MPath, aim, occluder: dict, via, density, grid, profile) -> np.ndarray:
    """The least costly of three ways round the occluder to the shadow's frontier: the scene's own
    via points, and detours passing its bounding box on either side with 0.9 m clearance. Each ends
    where its last leg towards the shadow's aim enters the shadow, 0.2 m short of it, so only the
    front of the footprint pokes into the unobserved space (a path that drives in deep stops the
    robot whatever the map holds: its 0.96 m² footprint alone would sweep 240 kg of unknown)."""
    lo, hi = np.array(occluder["bbox_min"][:2]), np.array(occluder["bbox_max"][:2])
    c = 0.9
    routes = [np.array(via, float).reshape(-1, 2),
              np.array([[lo[0] - 1.5, lo[1] - c], [hi[0] + 0.2, lo[1] - c]]),
              np.array([[lo[0] - 1.5, hi[1] + c], [hi[0] + 0.2, hi[1] + c]])]
    best, best_alpha = None, -1.0
    for r in routes:
        if len(r) == 0:
            continue
        end = entry(poly, r[-1], aim, beyond_m=-0.2)
        p = through([[0, 0], *r, end])
        a = score_paths(p[None], None, density, grid.origin_xy, grid.resolution_m, profile).alpha[0]
        if a > best_alpha:
            best, best_alpha = p, a
    return best


@pytest.fixture(scope="module")
def park():
    from replay.sim.scenarios import ParkScenario, SimParams

    sc = ParkScenario(SimParams.checked(seconds=0.1, camera=False, seed=7))
    return sc.truth_grid_frame(), sc.description()


def test_paper_example_trees_unknown_grass_alphas_and_grass_chosen(park, tmp_path):
    grid, desc = park
    assert {c.name: c.density_kg_m2 for c in PAPER_CLASSES}["Grass"] == 20.0
    regions = desc["layout"]["regions"]
    x0, y0, yaw0 = desc["layout"]["final_pose"]["xy_yaw"]
    assert abs(x0) < 1e-6 and abs(y0) < 1e-6 and abs(yaw0) < 1e-6  # the final pose is the origin, heading +x
    d = grid.layers["density_kg_m2"].copy()
    rows, cols = d.shape
    res, (ox, oy) = grid.resolution_m, grid.origin_xy
    X, Y = np.meshgrid(ox + (np.arange(cols) + 0.5) * res, oy + (np.arange(rows) + 0.5) * res)
    unseen = MPath(np.array(regions["occluded"]["polygon_xy"])).contains_points(np.c_[X.ravel(), Y.ravel()]).reshape(d.shape)
    m_r = 250.0
    d[unseen] = m_r  # never observed: the robot mass as a density

    profile = RobotProfile(mass_kg=m_r, width_m=0.8, length_m=1.2, height_m=1.0)
    trunks = np.array(regions["trees"]["trunks_xy"])
    nearest_trunk = trunks[np.argmin(np.hypot(*trunks.T))]
    grass_poly = MPath(np.array(regions["tall_grass"]["polygon_xy"]))
    grass_aim = np.array(regions["tall_grass"]["aim_xy"])
    occ = regions["occluded"]
    into_unknown = best_way_into(unseen_poly := MPath(np.array(occ["polygon_xy"])), np.array(occ["aim_xy"]),
                                 desc["objects"][occ["occluder_object_id"]], occ.get("via_xy", []), d, grid, profile)
    paths = np.stack([
        through([[0, 0], 0.5 * nearest_trunk, nearest_trunk]),                       # into the trees
        into_unknown,                                                                 # round the shack, nose into its shadow
        through([[0, 0], 0.5 * entry(grass_poly, np.zeros(2), grass_aim),            # onto the tall grass, 0.6 m in
                 entry(grass_poly, np.zeros(2), grass_aim, beyond_m=0.6)]),
    ])
    assert not unseen_poly.contains_point(into_unknown[-1])  # the end pose is at the frontier, its nose inside
    sc = score_paths(paths, None, d, grid.origin_xy, res, profile)
    trees, unknown, grass = sc.alpha
    print(f"paper example alphas: trees={trees:.3f} unknown={unknown:.3f} grass={grass:.3f} "
          f"swept_kg={np.round(sc.swept_mass_kg, 1).tolist()}")
    # what each candidate sweeps is what its name says
    only_unknown = np.where(unseen, m_r, 0.0).astype(np.float32)
    swept_unknown = score_paths(paths, None, only_unknown, grid.origin_xy, res, profile, unknown_kg_m2=0.0).swept_mass_kg
    assert swept_unknown[1] > 0.9 * sc.swept_mass_kg[1] and swept_unknown[0] == swept_unknown[2] == 0.0
    assert 0.25 <= trees <= 0.55, trees
    assert 0.55 <= unknown <= 0.8, unknown
    assert 0.85 <= grass <= 0.97, grass
    assert sc.chosen == 2
    # with the obstacle veto (the service's default): the path into the trees is blocked, the same choice
    vetoed = score_paths(paths, None, d, grid.origin_xy, res, profile, veto_kg_m2=OBSTACLE_KG_M2)
    assert vetoed.obstacle_cells[0] > 0 and vetoed.obstacle_cells[2] == 0 and vetoed.chosen == 2
    frame = PathScores(robot=grid.robot, seq=0, stamp_ns=grid.stamp_ns, frame_id="world", alpha=sc.alpha,
                       swept_mass_kg=sc.swept_mass_kg, length_m=sc.length_m, chosen=sc.chosen, paths=paths,
                       grid_seq=grid.seq)
    known = np.where(unseen, 0.0, grid.layers["known"]).astype(np.float32)
    cls = np.where(unseen, -1.0, grid.layers["class"]).astype(np.float32)
    gcls = np.where(unseen, -1.0, grid.layers["ground_class"]).astype(np.float32)
    shown = grid.model_copy(update={"layers": {**grid.layers, "density_kg_m2": d, "known": known, "class": cls,
                                               "ground_class": gcls},
                                    "robot_xy_yaw": np.array([x0, y0, yaw0])})
    png = plot_scores(shown, frame, tmp_path / "paper_example.png", title="park: trees / unknown / grass")
    if (out := __import__("os").environ.get("TTA_TEST_PICTURES")):  # keep the picture for people
        plot_scores(shown, frame, f"{out}/paper_example.png", title="park: trees / unknown / grass")
    assert png.stat().st_size > 20_000
