"""Pictures: ``tta plot scores`` (the paper's Fig. 5) and ``tta plot grid``.

  tta plot scores --recording REC.mcap --out paths.png     # last scores + the grid they were scored on
  tta plot scores --live --out paths.png                   # from a running pipeline (Zenoh)
  tta plot grid --recording REC.mcap --out grid.png [--key truth_grid]

With a recording that holds a grid but no ``paths/scores`` (e.g. a scenario's truth grid),
``--score`` scores the built-in seven-arc fan on it. Library use: services.path_scorer.pictures.
"""
from __future__ import annotations

import argparse
import sys
import time

from common.cli import add_common_arguments_after_subcommand


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="what", required=True, metavar="WHAT")
    for name, help_text in (("scores", "semantic + density grid with candidates coloured by alpha"),
                            ("grid", "every layer of a grid")):
        s = sub.add_parser(name, help=help_text)
        src = s.add_mutually_exclusive_group(required=True)
        src.add_argument("--recording", help="MCAP recording to read")
        src.add_argument("--live", action="store_true", help="take the next frames from live Zenoh")
        s.add_argument("--out", required=True, help="output PNG")
        s.add_argument("--key", default="grid", help="grid topic name (grid or truth_grid)")
        s.add_argument("--timeout", type=float, default=10.0, help="--live: seconds to wait")
        if name == "scores":
            s.add_argument("--score", action="store_true", help="score the built-in fan when there are no scores")
        add_common_arguments_after_subcommand(s)


def _from_recording(path: str, robot: str, grid_topic: str):
    from common.frames import Grid, PathScores
    from common.keys import Keys
    from common.recording import read_recording

    keys = Keys(robot)
    gk, sk = keys.topic(grid_topic), keys.topic("paths_scores")
    grids: dict[int, object] = {}
    last_grid, last_scores = None, None
    for m in read_recording(path, [gk, sk]):
        f = m.frame(Grid if m.key == gk else PathScores)
        if m.key == gk:
            last_grid = f
            grids[f.seq] = f
            if len(grids) > 64:
                grids.pop(next(iter(grids)))
        else:
            last_scores = f
    if last_scores is not None and last_scores.grid_seq in grids:
        return grids[last_scores.grid_seq], last_scores
    return last_grid, last_scores


def _live(cfg, grid_topic: str, want_scores: bool, timeout: float):
    import zenoh

    from common.bus import open_session
    from common.codec import FrameError, decode
    from common.frames import Grid, PathScores
    from common.keys import Keys

    keys = Keys(cfg.robot)
    grids: dict[int, object] = {}
    got: dict[str, object] = {}
    s = open_session(cfg.zenoh)
    try:
        def on_grid(sample):
            try:
                g = decode(sample.payload.to_bytes(), Grid, robot=cfg.robot)
                grids[g.seq] = g
                got["grid"] = g
            except FrameError:
                pass

        def on_scores(sample):
            try:
                got["scores"] = decode(sample.payload.to_bytes(), PathScores, robot=cfg.robot)
            except FrameError:
                pass

        subs = [s.declare_subscriber(keys.topic(grid_topic), zenoh.handlers.Callback(on_grid, indirect=False))]
        if want_scores:
            subs.append(s.declare_subscriber(keys.topic("paths_scores"), zenoh.handlers.Callback(on_scores, indirect=False)))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            sc = got.get("scores")
            if not want_scores and "grid" in got:
                break
            if sc is not None and sc.grid_seq in grids:
                break
            time.sleep(0.05)
        for sub in subs:
            sub.undeclare()
    finally:
        s.close()
    sc = got.get("scores")
    if sc is not None and sc.grid_seq in grids:
        return grids[sc.grid_seq], sc
    return got.get("grid"), sc


def fan_scores(grid, profile):
    """PathScores of the built-in seven-arc fan from the grid's robot pose (for grids without scores)."""
    from common.config import OBSTACLE_KG_M2
    from common.frames import PathScores
    from services.path_scorer.candidates import paper_fan
    from services.path_scorer.scoring import score_paths

    x, y, yaw = grid.robot_xy_yaw
    paths = paper_fan(x, y, yaw)
    sc = score_paths(paths, None, grid.layers["density_kg_m2"], grid.origin_xy, grid.resolution_m, profile,
                     veto_kg_m2=OBSTACLE_KG_M2)  # as the service scores them by default
    return PathScores(robot=grid.robot, seq=0, stamp_ns=grid.stamp_ns, frame_id="world", alpha=sc.alpha,
                      swept_mass_kg=sc.swept_mass_kg, length_m=sc.length_m, chosen=sc.chosen, paths=paths,
                      obstacle_cells=sc.obstacle_cells.astype("int32"), grid_seq=grid.seq)


def main(args: argparse.Namespace) -> int:
    from common.cli import config_from_args
    from services.path_scorer.pictures import plot_grid, plot_scores

    cfg = config_from_args(args)
    want = args.what == "scores"
    if args.recording:
        grid, scores = _from_recording(args.recording, cfg.robot, args.key)
    else:
        grid, scores = _live(cfg, args.key, want and not getattr(args, "score", False), args.timeout)
    if grid is None:
        print(f"tta plot {args.what}: no {args.key} frame found", file=sys.stderr)
        return 1
    if not want:
        plot_grid(grid, args.out, [c.name for c in cfg.classes])
        print(f"wrote {args.out}")
        return 0
    if scores is None:
        if not args.score:
            print("tta plot scores: no paths/scores found (use --score to score the built-in fan)", file=sys.stderr)
            return 1
        scores = fan_scores(grid, cfg.robot_profile)
    plot_scores(grid, scores, args.out, [c.name for c in cfg.classes])
    choice = (f"chosen #{scores.chosen} alpha {scores.alpha[scores.chosen]:.3f}" if scores.chosen >= 0
              else "none chosen (every candidate blocked by an obstacle)" if scores.obstacle_cells is not None
              else "none chosen")
    print(f"wrote {args.out}: {len(scores.alpha)} candidates, {choice}")
    return 0
