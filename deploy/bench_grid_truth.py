"""Grid against the scenario's truth: ``tta bench grid-truth --recording REC --outputs OUT --json F``.

``REC`` is a scenario recording (``tta sim``, with ``truth/pose`` and ``truth/grid``), ``OUT`` a
recording of the pipeline's outputs on it (``tta demo`` writes ``out/demo/outputs.mcap``). The last
grid is aligned to the truth with the odometry pose at the grid's own stamp and judged as a planner
would (:func:`deploy.metrics.grid_truth_scores`): obstacle precision / recall with 0.2 m tolerance,
grass and bare ground called obstacles, ground_z error, on observed cells within 15 m of the robot.
The scenario's walking pedestrian is judged apart: where it stands at the grid's stamp
(``mover_called_obstacle``; its last 2 s are left out of the other scores), and where it was 2 s or
more before, the fraction of those cells still called obstacles (``trail_called_obstacle``: a map
that never clears says ~1).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--recording", required=True, help="scenario recording with truth/pose and truth/grid")
    p.add_argument("--outputs", required=True, help="recording of the pipeline's outputs (odom/pose, grid)")
    p.add_argument("--radius", type=float, default=15.0, help="judge cells within this many metres of the robot")
    p.add_argument("--tol", type=float, default=0.2, help="obstacle position tolerance (m)")
    p.add_argument("--all-grids", action="store_true", help="score every grid, not only the last one")
    from deploy.grid_rebuild import add_rebuild_arguments

    add_rebuild_arguments(p)


def frames(path: Path, key: str):
    from common.codec import decode
    from common.recording import read_recording

    for m in read_recording(path, [key]):
        yield decode(m.data)


def score_grids(recording: Path, outputs: Path, robot: str = "r1", radius_m: float = 15.0, tol_m: float = 0.2,
                every: bool = False, grids: list | None = None) -> dict:
    """Truth scores of the last grid (``every``: of each grid, and their mean) of ``outputs``, or of
    ``grids`` (Grid frames) when given (``outputs`` still gives the poses)."""
    from common.keys import Keys
    from deploy import metrics as M

    k = Keys(robot)
    truth = next(iter(frames(recording, k.topic("truth_grid"))), None)
    truth_poses = list(frames(recording, k.topic("truth_pose")))
    est = list(frames(outputs, k.topic("odom_pose")))
    if grids is None:
        grids = list(frames(outputs, k.topic("grid")))
    if truth is None or not grids or not est:
        return {"reason": "no truth/grid" if truth is None else "no grid output" if not grids else "no odom/pose"}
    poses = {p.stamp_ns: p for p in est}
    scene = next(iter(frames(recording, k.topic("truth_scene"))), None)
    desc = json.loads(scene.json_text) if scene is not None else {}
    movers, start_ns = desc.get("movers", []), int(desc.get("run", {}).get("start_ns", 0))

    def one(g):
        T = M.pose_alignment_at(est, truth_poses, g.stamp_ns)
        if T is None:
            return {"reason": "no pose at the grid's stamp"}
        at = poses.get(g.stamp_ns)
        xy = at.T_world_lidar[:2, 3] if at is not None else g.robot_xy_yaw[:2]
        stamp_s = (g.stamp_ns - start_ns) * 1e-9
        out = {**M.grid_truth_scores(g, truth, T, np.asarray(xy), radius_m, tol_m, movers=movers, stamp_s=stamp_s),
               "grid_seq": g.seq}
        if movers:
            out.update(M.trail_scores(g, T, movers, stamp_s))
        return out

    out = {"last": one(grids[-1]), "grids": len(grids)}
    if every:
        rows = [one(g) for g in grids]
        out["per_grid"] = rows
        for key in ("obstacle_precision", "obstacle_recall", "grass_called_obstacle", "bare_ground_called_obstacle",
                    "ground_z_mae_m"):
            v = [r[key] for r in rows if r.get(key) is not None]
            out.setdefault("mean", {})[key] = round(float(np.mean(v)), 4) if v else None
    return out


def main(args: argparse.Namespace) -> int:
    from common.bench_report import write_json

    grids = None
    if args.rebuild:
        from deploy.grid_rebuild import rebuilt_from_args

        g = rebuilt_from_args(args)
        grids = [g] if g is not None else []
    res = score_grids(Path(args.recording), Path(args.outputs), args.robot or "r1", args.radius, args.tol, args.all_grids,
                      grids=grids)
    last = res.get("last", res)
    for key in ("cells", "obstacle_precision", "obstacle_recall", "grass_called_obstacle", "bare_ground_called_obstacle",
                "ground_z_mae_m", "grass_density_median_kg_m2", "classified_fraction", "mover_cells", "mover_called_obstacle",
                "trail_cells", "trail_called_obstacle",
                "reason"):
        if key in last:
            print(f"{key:30s} {last[key]}")
    write_json(args.json, {"bench": "grid-truth", "recording": str(args.recording), "outputs": str(args.outputs), **res})
    return 0
