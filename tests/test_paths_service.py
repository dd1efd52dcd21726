"""`tta run path_scorer` as a real process over a real router: built-in and posted candidates, the
paths/score queryable, bad input."""
from __future__ import annotations

import numpy as np
import zenoh
from conftest import status_of, wait_for, wait_service

from common.codec import decode, encode
from common.frames import Grid, PathCandidates, PathScores, RobotProfile
from services.path_scorer.scoring import score_paths


def _grid(seq=0, robot="r1") -> Grid:
    d = np.zeros((100, 100), np.float32)
    d[52:60, 60:66] = 2400.0  # a block ahead-left of the robot at the centre
    d[:, 90:] = 250.0         # unknown far ahead
    layers = {"density_kg_m2": d, "known": (d != 250).astype(np.float32), "class": np.zeros_like(d)}
    return Grid(robot=robot, seq=seq, stamp_ns=seq + 1, frame_id="world", origin_xy=np.array([-5.0, -5.0]),
                resolution_m=0.1, layers=layers, robot_xy_yaw=np.array([0.0, 0.0, 0.0]))


def _candidates(seq=0, robot="r1") -> PathCandidates:
    t = np.linspace(0, 4, 20)
    straight = np.stack([t, np.zeros_like(t)], axis=1)
    left = np.stack([t, 0.15 * t ** 1.5], axis=1)
    right = np.stack([t, -0.2 * t], axis=1)
    return PathCandidates(robot=robot, seq=seq, stamp_ns=5, frame_id="world", paths=np.stack([straight, left, right]),
                          robot_profile=RobotProfile(mass_kg=250.0, width_m=0.8, length_m=1.2))


def test_path_scorer_scores_builtin_and_posted_candidates_and_answers_queries(spawn, session):
    proc = spawn("run", "path_scorer", "--opt", "candidates_timeout_s=30")
    wait_service(session, "path_scorer", timeout=60)
    got: list[PathScores] = []
    session.declare_subscriber("tta/r1/paths/scores", zenoh.handlers.Callback(
        lambda s: got.append(decode(s.payload.to_bytes(), PathScores)), indirect=False))
    pub_grid = session.declare_publisher("tta/r1/grid", congestion_control=zenoh.CongestionControl.BLOCK)
    pub_cand = session.declare_publisher("tta/r1/paths/candidates", congestion_control=zenoh.CongestionControl.BLOCK)
    grid = _grid()
    pub_grid.put(encode(grid))
    assert wait_for(lambda: len(got) >= 1, 15), proc.log()
    fan = got[0]
    assert fan.alpha.shape == (7,) and fan.candidates_seq == -1 and fan.grid_seq == 0 and fan.paths.shape == (7, 56, 3)
    assert 0 <= fan.chosen < 7 and fan.alpha[fan.chosen] == fan.alpha.max()
    # the obstacle veto (default on): the arcs into the block are blocked, the chosen one is not
    assert fan.obstacle_cells is not None and fan.obstacle_cells[fan.chosen] == 0 and (fan.obstacle_cells > 0).any()
    # the fan starts at base_link: 0.3 m behind the LiDAR (grid.robot_xy_yaw (0, 0, 0)), default profile
    np.testing.assert_allclose(fan.paths[:, 0, :2], np.tile([-0.3, 0.0], (7, 1)), atol=1e-9)

    cand = _candidates(seq=3)
    pub_cand.put(encode(cand))
    assert wait_for(lambda: any(s.candidates_seq == 3 for s in got), 10), proc.log()
    posted = next(s for s in got if s.candidates_seq == 3)
    want = score_paths(cand.paths, None, grid.layers["density_kg_m2"], grid.origin_xy, 0.1, cand.robot_profile)
    np.testing.assert_allclose(posted.alpha, want.alpha, atol=1e-12)
    np.testing.assert_allclose(posted.swept_mass_kg, want.swept_mass_kg)
    assert posted.chosen == want.chosen == 2 and posted.alpha[1] < 0.5  # the left path hits the block
    assert posted.obstacle_cells[1] > 0 and posted.obstacle_cells[2] == 0
    np.testing.assert_array_equal(posted.paths, cand.paths)

    # a new grid re-scores the recent posted candidates
    n = len(got)
    pub_grid.put(encode(_grid(seq=1)))
    assert wait_for(lambda: any(s.grid_seq == 1 and s.candidates_seq == 3 for s in got[n:]), 10)

    # on demand: the query payload is the candidates, the reply their scores
    replies = list(session.get("tta/r1/paths/score", payload=encode(_candidates(seq=9)), timeout=5))
    assert replies and replies[0].ok is not None, [r.err.payload.to_bytes() for r in replies if r.err]
    q = decode(replies[0].ok.payload.to_bytes(), PathScores)
    np.testing.assert_allclose(q.alpha, want.alpha, atol=1e-12)
    assert q.candidates_seq == 9 and q.grid_seq == 1
    bad = list(session.get("tta/r1/paths/score", payload=b"\x00junk", timeout=5))
    assert bad and bad[0].err is not None and "msgpack" in bad[0].err.payload.to_bytes().decode()
    degenerate = _candidates(seq=10).model_copy(update={"paths": np.zeros((2, 4, 2))})
    bad = list(session.get("tta/r1/paths/score", payload=encode(degenerate), timeout=5))
    assert bad and bad[0].err is not None and "degenerate" in bad[0].err.payload.to_bytes().decode()

    # bad input on the topics: degenerate candidates, another robot's grid, NaN paths -> counted rejections
    # (one at a time: the inputs are latest-only, a newer frame would replace one not yet handled)
    nan = _candidates(seq=11)
    body = encode(nan).replace(np.float64(4.0).tobytes(), np.float64(np.nan).tobytes())
    for pub, payload in ((pub_cand, encode(degenerate)), (pub_grid, encode(_grid(seq=2, robot="r2"))), (pub_cand, body)):
        before = status_of(session, "path_scorer")["rejected"]
        pub.put(payload)
        st = wait_for(lambda b=before: (s := status_of(session, "path_scorer")) and s["rejected"] >= b + 1 and s, 10)
        assert st and st["rejected"] == before + 1, st
    log = proc.log()
    assert "Traceback" not in log and "degenerate" in log and "field=robot" in log
