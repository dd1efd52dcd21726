"""Solid green things against tall grass on the ``safety`` scenario: ``tta bench safety --recording REC --outputs OUT``.

``REC`` is a ``safety`` scenario recording (``tta sim --scenario safety``; ``tta demo --scenario safety``
caches it under ``out/recordings/``), ``OUT`` the pipeline's outputs on it (``tta demo`` writes
``OUT/outputs.mcap``). Judged on the last grid, aligned with the truth by the odometry pose at the
grid's own stamp as :func:`deploy.metrics.grid_truth_scores` does, over the grid's observed cells:

- per solid green object of ``layout.safety.solid_green`` (painted post, tarpaulin, persons in green /
  khaki; truth ¬Plants, 2400 kg/m²): its cells are the truth cells inside its bounding box that the
  truth calls obstacles; ``density_median_kg_m2`` and ``share_ge_1000`` over the grid cells that fall
  on them, ``detected`` = the share of those with a grid obstacle within ``--tol`` (target: 1000 kg/m²
  or more over all of them);
- tall grass (and, apart, bushes): the truth Plants cells inside each patch's box and not within
  ``--tol`` of a true obstacle; ``density_median_kg_m2`` and ``share_le_100`` (target: 100 kg/m² or less);
- paths: for the last ``paths/scores`` and every one published, the candidates whose footprint
  (the robot profile's rectangle on each pose) covers a solid green object's cells, the chosen one and
  whether it crosses one (target: never); ``truth_alphas`` / ``truth_chosen``: the same candidates
  scored on the truth grid (what a perfect grid would make the scorer choose).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--recording", required=True, help="safety scenario recording (truth/scene, truth/grid, truth/pose)")
    p.add_argument("--outputs", required=True, help="recording of the pipeline's outputs (odom/pose, grid, paths/scores)")
    p.add_argument("--tol", type=float, default=0.2, help="position tolerance for 'detected' (m)")
    p.add_argument("--rescore", nargs="*", metavar="KEY=VALUE", default=None,
                   help="judge the paths of the recorded grids re-scored by today's path scorer (its --opt "
                        "options, e.g. veto_kg_m2=none), not the recorded paths/scores")
    from deploy.grid_rebuild import add_rebuild_arguments

    add_rebuild_arguments(p)  # the grid figures of the rebuilt last grid; the paths stay the recorded ones


def _object_cells(truth, desc: dict, ids: list[int], want: str, tol_m: float) -> np.ndarray:
    """Truth-grid mask of the cells of objects ``ids``: inside their boxes, and truth obstacles
    (``want`` = solid) or truth Plants not within ``tol_m`` of a truth obstacle (``want`` = plants)."""
    from scipy.ndimage import binary_dilation

    from common.config import CLASS_NAMES
    from deploy.metrics import OBSTACLE_KG_M2, PLANT_NAMES, _disc

    dens, cls = truth.layers["density_kg_m2"], truth.layers["class"]
    res = truth.resolution_m
    rows, cols = dens.shape
    X = truth.origin_xy[0] + (np.arange(cols) + 0.5) * res
    Y = truth.origin_xy[1] + (np.arange(rows) + 0.5) * res
    box = np.zeros(dens.shape, bool)
    for i in ids:
        o = desc["objects"][i]
        (x0, y0), (x1, y1) = o["bbox_min"][:2], o["bbox_max"][:2]
        box |= ((Y >= y0) & (Y <= y1))[:, None] & ((X >= x0) & (X <= x1))[None, :]
    obst = dens >= OBSTACLE_KG_M2
    if want == "solid":
        return box & obst
    plant_ids = [CLASS_NAMES.index(n) for n in PLANT_NAMES]
    near_obst = binary_dilation(obst, _disc(max(1, int(round(tol_m / res)))))
    return box & np.isin(cls, plant_ids) & ~near_obst


def _footprint_hits(paths_truth: np.ndarray, cells_xy: np.ndarray, length_m: float, width_m: float) -> int:
    """How many points of ``cells_xy`` (N, 2) some pose's footprint (``length_m`` along its yaw ×
    ``width_m``, centred) of one path (P, 3: x, y, yaw in the truth frame) covers (0: none)."""
    if not len(cells_xy):
        return 0
    d = cells_xy[None, :, :] - paths_truth[:, None, :2]
    c, s = np.cos(paths_truth[:, 2])[:, None], np.sin(paths_truth[:, 2])[:, None]
    along, across = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
    return int(((np.abs(along) <= length_m / 2) & (np.abs(across) <= width_m / 2)).any(axis=0).sum())


def _paths_in_truth(scores, T: np.ndarray) -> np.ndarray:
    """(K, P, 3) x, y, yaw of ``scores.paths`` mapped into the truth frame by ``T`` (4×4)."""
    P = np.asarray(scores.paths, np.float64)
    xy = P[..., :2] @ T[:2, :2].T + T[:2, 3]
    if P.shape[-1] >= 3:
        yaw = P[..., 2] + np.arctan2(T[1, 0], T[0, 0])
    else:  # (x, y) paths: the segment direction
        d = np.diff(xy, axis=1, append=xy[:, -1:] + (xy[:, -1:] - xy[:, -2:-1]))
        yaw = np.arctan2(d[..., 1], d[..., 0])
    return np.concatenate([xy, yaw[..., None]], axis=-1)


def rescored(grids: list, options: dict[str, str], cfg=None) -> list:
    """PathScores of each grid (in order) from the path scorer service object run offline
    (:meth:`common.service.Runner.offline`: its built-in candidates and options, no Zenoh)."""
    from common.codec import decode, encode
    from common.config import TtaConfig
    from common.options import coerce_strings
    from common.service import Runner
    from services.path_scorer.node import PathScorer

    scorer = PathScorer(cfg or TtaConfig(), coerce_strings(PathScorer.options_model, options))
    runner = Runner.offline(scorer)
    for g in grids:
        runner.inbox.push("grid", encode(g), 0)
        runner.drain()
    return [decode(p) for p, _ in scorer._publishers["paths_scores"].sent]


def safety_scores(recording: Path, outputs: Path, robot: str = "r1", tol_m: float = 0.2,
                  rescore: dict[str, str] | None = None, last_grid=None) -> dict:
    """The figures of the module docstring for one run (``rescore``: of the grids' paths re-scored
    with those path scorer options, :func:`rescored`; ``last_grid``: the grid figures of this Grid
    instead of the recorded last one, e.g. a rebuild's)."""
    from scipy.ndimage import binary_dilation

    from common.frames import RobotProfile
    from common.keys import Keys
    from deploy import metrics as M
    from deploy.bench_grid_truth import frames
    from services.path_scorer.scoring import score_paths

    k = Keys(robot)
    truth = next(iter(frames(recording, k.topic("truth_grid"))), None)
    scene = next(iter(frames(recording, k.topic("truth_scene"))), None)
    truth_poses = list(frames(recording, k.topic("truth_pose")))
    est = list(frames(outputs, k.topic("odom_pose")))
    grids = list(frames(outputs, k.topic("grid")))
    scores = list(frames(outputs, k.topic("paths_scores"))) if rescore is None else rescored(grids, rescore)
    if truth is None or scene is None:
        return {"reason": "no truth/grid or truth/scene in the recording"}
    desc = json.loads(scene.json_text)
    safety = desc.get("layout", {}).get("safety")
    if safety is None:
        return {"reason": "the recording is not a safety scenario (no layout.safety)"}
    masks = {"solid_green": {o["name"]: _object_cells(truth, desc, o["object_ids"], "solid", tol_m) for o in safety["solid_green"]},
             "tall_grass": {o["name"]: _object_cells(truth, desc, o["object_ids"], "plants", tol_m) for o in safety["tall_grass"]},
             "bushes": {o["name"]: _object_cells(truth, desc, o["object_ids"], "plants", tol_m) for o in safety["bushes"]}}
    out: dict = {"grids": len(grids), "scores_published": len(scores)}
    if (grids or last_grid is not None) and est:
        g = grids[-1] if last_grid is None else last_grid
        T = M.pose_alignment_at(est, truth_poses, g.stamp_ns)
        if T is None:
            out["grid"] = {"reason": "no pose at the grid's stamp"}
        else:
            out["grid"] = _grid_figures(g, truth, T, masks, tol_m, binary_dilation, M)
    else:
        out["grid"] = {"reason": "no grid output" if not grids else "no odom/pose"}
    rp = RobotProfile()
    solid_xy = {}
    tr = truth.resolution_m
    for name, m in masks["solid_green"].items():
        r, c = np.nonzero(m)
        solid_xy[name] = np.stack([truth.origin_xy[0] + (c + 0.5) * tr, truth.origin_xy[1] + (r + 0.5) * tr], 1)

    def judge(s) -> dict | None:
        if s.paths is None or not len(s.alpha):
            return None
        T = M.pose_alignment_at(est, truth_poses, s.stamp_ns)
        if T is None:
            return None
        P = _paths_in_truth(s, T)
        ref = score_paths(np.ascontiguousarray(P), None, truth.layers["density_kg_m2"].astype(np.float32),
                          truth.origin_xy, truth.resolution_m, rp,  # the same candidates on the truth grid
                          veto_kg_m2=M.OBSTACLE_KG_M2)
        hits = [{n: _footprint_hits(P[i], xy, rp.length_m, rp.width_m) for n, xy in solid_xy.items()} for i in range(len(P))]
        crosses = [[n for n, c in h.items() if c] for h in hits]
        return {"alphas": [round(float(a), 4) for a in s.alpha], "chosen": int(s.chosen), "crosses": crosses,
                "chosen_crosses": crosses[s.chosen] if s.chosen >= 0 else [],
                "crossed_truth_cells": [{n: c for n, c in h.items() if c} for h in hits],
                "clear_candidates": [i for i, c in enumerate(crosses) if not c],
                "blocked": [] if s.obstacle_cells is None else [int(i) for i in np.flatnonzero(s.obstacle_cells > 0)],
                "truth_alphas": [round(float(a), 4) for a in ref.alpha], "truth_chosen": int(ref.chosen),
                "truth_blocked": [int(i) for i in np.flatnonzero(ref.obstacle_cells > 0)]}

    judged = [j for j in (judge(s) for s in scores) if j is not None]
    if judged:
        out["paths"] = {"last": judged[-1], "judged": len(judged),
                        "chosen_crossing_solid": sum(1 for j in judged if j["chosen_crosses"]),
                        "chosen_crossing_by_object": {n: sum(1 for j in judged if n in j["chosen_crosses"]) for n in solid_xy},
                        "clear_candidate_available": sum(1 for j in judged if j["clear_candidates"]),
                        "none_chosen": sum(1 for j in judged if j["chosen"] < 0),
                        "chosen_per_score": [j["chosen"] for j in judged]}
    else:
        out["paths"] = {"reason": "no paths/scores with paths"}
    return out


def _grid_figures(g, truth, T, masks, tol_m, binary_dilation, M) -> dict:
    est = g.layers["density_kg_m2"]
    known = g.layers.get("known")
    _, _, _, Rc, Cc, inside = M.truth_cells(g, truth, T)
    obs = inside & (known > 0.5 if known is not None else True)
    pred_near = binary_dilation((est >= M.OBSTACLE_KG_M2) & obs, M._disc(max(1, int(round(tol_m / g.resolution_m)))))

    def figures(mask: np.ndarray, solid: bool) -> dict:
        on = obs & mask[Rc, Cc]
        n = int(on.sum())
        row = {"truth_cells": int(mask.sum()), "grid_cells": n}
        if not n:
            return {**row, "reason": "not observed"}
        v = est[on].astype(np.float64)
        row["density_median_kg_m2"] = round(float(np.median(v)), 1)
        for layer, key in (("classified", "classified_share"), ("p_plants", "p_plants_median")):
            if layer in g.layers:  # why: columns with spectral evidence, and how plant-like it was
                x = g.layers[layer][on].astype(np.float64)
                row[key] = round(float((x > 0.5).mean() if layer == "classified" else np.nanmedian(x)), 4)
        if solid:
            row["share_ge_1000"] = round(float((v >= 1000.0).mean()), 4)
            row["detected"] = round(float(pred_near[on].mean()), 4)
        else:
            row["share_le_100"] = round(float((v <= 100.0).mean()), 4)
        return row

    res = {kind: {name: figures(m, kind == "solid_green") for name, m in ms.items()} for kind, ms in masks.items()}
    for kind in ("tall_grass", "bushes"):  # all patches together
        allm = np.zeros(truth.layers["density_kg_m2"].shape, bool)
        for m in masks[kind].values():
            allm |= m
        res[f"{kind}_all"] = figures(allm, False)
    res["grid_seq"], res["resolution_m"] = int(g.seq), float(g.resolution_m)
    return res


def main(args: argparse.Namespace) -> int:
    from common.bench_report import write_json
    from deploy.cmd_run import parse_options

    rescore = None if args.rescore is None else parse_options(args.rescore)
    last_grid = None
    if args.rebuild:
        from deploy.grid_rebuild import rebuilt_from_args

        last_grid = rebuilt_from_args(args)
    res = safety_scores(Path(args.recording), Path(args.outputs), args.robot or "r1", args.tol, rescore, last_grid)
    grid = res.get("grid", {})
    for name, row in grid.get("solid_green", {}).items():
        print(f"{name:22s} median={row.get('density_median_kg_m2')} kg/m² share>=1000={row.get('share_ge_1000')} "
              f"detected={row.get('detected')} cells={row.get('grid_cells')} classified={row.get('classified_share')} "
              f"p_plants={row.get('p_plants_median')}")
    for kind in ("tall_grass_all", "bushes_all"):
        row = grid.get(kind, {})
        print(f"{kind:22s} median={row.get('density_median_kg_m2')} kg/m² share<=100={row.get('share_le_100')} "
              f"cells={row.get('grid_cells')} classified={row.get('classified_share')} p_plants={row.get('p_plants_median')}")
    paths = res.get("paths", {})
    if "last" in paths:
        last = paths["last"]
        print(f"paths: chosen={last['chosen']} crosses={last['chosen_crosses']} alphas={last['alphas']}")
        print(f"       on the truth grid: chosen={last['truth_chosen']} alphas={last['truth_alphas']}")
        print(f"       truth cells of solid green objects under each candidate: {last['crossed_truth_cells']}; chosen crossing a solid green object in "
              f"{paths['chosen_crossing_solid']}/{paths['judged']} scores {paths['chosen_crossing_by_object']}")
        if "none_chosen" in paths:
            print(f"       every candidate blocked by the veto in {paths['none_chosen']}/{paths['judged']} scores")
    for key in ("reason",):
        if key in res:
            print(res[key])
    write_json(args.json, {"bench": "safety", "recording": str(args.recording), "outputs": str(args.outputs), **res})
    return 0
