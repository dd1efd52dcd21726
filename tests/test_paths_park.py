"""The paper's example (DESIGN §1.7) on the park scenario: a candidate through trees, one into
unobserved space and one over grass get alphas of the order of 0.4 / 0.7 / 0.9 and the grass path
is chosen (Plants 20 kg/m², ¬Plants 2400 kg/m², m_R 250 kg).

The grid is the scenario's truth grid (the paper's map → grid rule on the true geometry) with the
scene description's ``occluded`` region (the LiDAR shadow of the shack seen from the final pose)
set to unknown = m_R read as kg/m², as the pipeline's grid leaves it. The three candidates start at
the final pose; their waypoints were laid by hand on the seed-7 layout (region jitter is seeded).
Measured (seed 7): trees 0.486, unknown 0.697, grass 0.925 (swept 180.6 / 90.4 / 19.4 kg).
"""
from __future__ import annotations

import numpy as np
import pytest
from matplotlib.path import Path as MPath

from common.config import PAPER_CLASSES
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

    trunks = np.array(regions["trees"]["trunks_xy"])
    nearest_trunk = trunks[np.argmin(np.hypot(*trunks.T))]
    paths = np.stack([
        through([[0, 0], [2.5, -1.0], nearest_trunk]),                              # into the trees
        through([[0, 0], [5, -1.0], [8.0, -1.95], [11.0, -2.0], [11.4, -1.2]]),     # round the shack, nose into its shadow
        through([[0, 0], [2, 0.5], [4.2, 2.4]]),                                     # onto the tall grass
    ])
    profile = RobotProfile(mass_kg=m_r, width_m=0.8, length_m=1.2, height_m=1.0)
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
