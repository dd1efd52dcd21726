"""The whole pipeline on the built-in scenario: ``tta demo [--scenario park] [--out out/demo]``.

1. generates the scenario recording with ground truth (``tta sim``'s generator), or reuses the one
   cached under ``out/recordings/`` for the same scenario, seed and length;
2. starts a router and every service as its own process, peer-to-peer on loopback (the launcher);
3. replays the recording's sensor keys through them (progress bar) and records every output
   (``OUT/outputs.mcap``);
4. stops everything and writes ``OUT/metrics.json`` (latency p50/p95/p99 scan→scores and per stage,
   frames dropped per service, segmentation IoU/F1 against ``truth/labels``, odometry drift against
   ``truth/pose``, grid density MAE against ``truth/grid``, alpha per candidate path and the chosen
   one), ``OUT/grid.png``, ``OUT/paths.png``, and prints a short summary.

Services that are not implemented yet are reported (``missing`` in metrics.json); the longest
pipeline that exists runs, and a metric whose stage is missing says so instead of a number.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path

#: the common flags this verb takes (common.cli.add_common_arguments)
COMMON_FLAGS = ("config", "robot", "connect")


log = logging.getLogger("tta.demo")

#: outputs kept in OUT/outputs.mcap (what the metrics and pictures need)
RECORDED = ("odom_pose", "fusion_cloud", "grid", "paths_scores")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="park", help="built-in scenario (default park)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--seconds", type=float, default=10.0, help="length of the generated scenario (s)")
    p.add_argument("--out", default="out/demo", help="output directory (pictures, metrics.json, outputs.mcap, logs/)")
    p.add_argument("--recording", default=None, help="use this recording instead of generating one")
    p.add_argument("--cache", default="out/recordings", help="where generated recordings are kept for reuse")
    p.add_argument("--rate", default="1.0", help="replay rate: 1.0 = sensor time, 2.0 = twice as fast, max")
    p.add_argument("--services", default=None, help="comma-separated subset of the pipeline (default: all)")
    p.add_argument("--no-progress", action="store_true")


# --- the recording --------------------------------------------------------------------------------

def scenario_recording(scenario: str, seed: int, seconds: float, cache: str | Path, progress: bool = True,
                       lidar_rate_hz: float = 10.0, camera_rate_hz: float | None = None) -> Path:
    """The cached recording for (scenario, seed, seconds, rates), generated on first use (atomically).
    ``camera_rate_hz`` None: a camera frame with every LiDAR sweep."""
    from replay.sim.scenarios import SIM_VERSION, SimParams, make_scenario

    rate = "" if lidar_rate_hz == 10.0 else f"-{lidar_rate_hz:g}hz"
    if camera_rate_hz is not None and camera_rate_hz != lidar_rate_hz:
        rate += f"-cam{camera_rate_hz:g}hz"
    path = Path(cache) / f"{scenario}-seed{seed}-{seconds:g}s{rate}-v{SIM_VERSION}.mcap"
    if path.is_file() and path.stat().st_size > 0:
        log.info("recording_reused path=%s", path)
        return path
    params = SimParams.checked(scenario=scenario, seed=seed, seconds=seconds, lidar_rate_hz=lidar_rate_hz,
                               camera_rate_hz=camera_rate_hz)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}.mcap")
    t0 = time.monotonic()
    sc = make_scenario(params)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=getattr(sc, "n_scans", None), unit="scan", desc=f"sim {scenario}", leave=False)
    try:
        sc.write(tmp, progress=(lambda k: bar.update(1)) if bar is not None else None)
    finally:
        if bar is not None:
            bar.close()
    tmp.replace(path)
    log.info("recording_generated path=%s seconds=%.1f", path, time.monotonic() - t0)
    return path


# --- metrics from the recordings ------------------------------------------------------------------

def _frames(path: Path, key: str):
    from deploy.bench_grid_truth import frames

    return frames(path, key)


def compute_metrics(recording: Path, outputs: Path | None, robot: str = "r1") -> dict:
    """Segmentation, odometry, grid and path metrics of ``outputs`` against the truth in ``recording``."""
    from common.keys import Keys
    from deploy import metrics as M

    k = Keys(robot)
    out: dict = {}
    have = outputs is not None and outputs.is_file()
    # segmentation: clouds (in scan order) paired with the scan and its labels
    seg = M.SegmentationScores()
    if have:
        labels = {f.scan_seq: f for f in _frames(recording, k.topic("truth_labels"))}
        scans = {f.seq: f for f in _frames(recording, k.topic("lidar_scan"))}
        for cloud in _frames(outputs, k.topic("fusion_cloud")):
            if cloud.scan_seq in labels and cloud.scan_seq in scans:
                seg.add(cloud, labels[cloud.scan_seq], scans[cloud.scan_seq])
        del labels, scans
    out["segmentation"] = seg.result() if seg.scans else {"iou": None, "f1": None, "reason": "no fusion/cloud output"}
    est = list(_frames(outputs, k.topic("odom_pose"))) if have else []
    truth_poses = list(_frames(recording, k.topic("truth_pose")))
    out["odometry"] = (M.odometry_drift(est, truth_poses) if est
                       else {"drift_pct": None, "reason": "no odom/pose output"})
    grids = list(_frames(outputs, k.topic("grid"))) if have else []
    truth_grid = next(iter(_frames(recording, k.topic("truth_grid"))), None)
    if grids and truth_grid is not None:  # the grid is in the odometry's world frame: align it to the field's
        out["grid"] = {**M.grid_error(grids[-1], truth_grid, M.frame_alignment(est, truth_poses)), "grids": len(grids)}
    else:
        out["grid"] = {"density_mae_kg_m2": None, "reason": "no grid output" if not grids else "no truth/grid"}
    if grids and truth_grid is not None:  # as a planner would judge it (tta bench grid-truth)
        from deploy.bench_grid_truth import score_grids

        out["grid_truth"] = score_grids(recording, outputs, robot)["last"]
    scores = list(_frames(outputs, k.topic("paths_scores"))) if have else []
    out["paths"] = {**M.path_summary(scores[-1] if scores else None), "scores_published": len(scores)}
    out["_last_grid"], out["_last_scores"] = (grids[-1] if grids else None), (scores[-1] if scores else None)
    return out


def _pictures(out_dir: Path, grid, scores) -> dict[str, str]:
    made = {}
    try:
        from services.path_scorer.pictures import plot_grid, plot_scores
    except ImportError:  # the path scorer's picture module is not there: draw the density layer here
        plot_grid = plot_scores = None
    if grid is not None:
        if plot_grid is not None:
            plot_grid(grid, out_dir / "grid.png")
        else:
            _plot_grid(grid, out_dir / "grid.png")
        made["grid"] = str(out_dir / "grid.png")
    if grid is not None and scores is not None and plot_scores is not None:
        plot_scores(grid, scores, out_dir / "paths.png")
        made["paths"] = str(out_dir / "paths.png")
    return made


def _plot_grid(grid, path: Path) -> None:
    """Density layer of a Grid in world metres (used until the path scorer's plot module exists)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = grid.layers["density_kg_m2"]
    r, c = d.shape
    ext = [grid.origin_xy[0], grid.origin_xy[0] + c * grid.resolution_m, grid.origin_xy[1],
           grid.origin_xy[1] + r * grid.resolution_m]
    fig, ax = plt.subplots(figsize=(6, 6))
    im = ax.imshow(d, origin="lower", extent=ext, cmap="viridis")
    ax.plot(*grid.robot_xy_yaw[:2], "r^")
    fig.colorbar(im, ax=ax, label="density kg/m²")
    ax.set_xlabel("x (m, world)")
    ax.set_ylabel("y (m, world)")
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)


def build_metrics(result, recording: Path, args_info: dict) -> tuple[dict, dict]:
    """metrics.json content (and the pictures' inputs) from a RunResult."""
    from deploy.graph import PIPELINE
    from deploy.metrics import percentiles

    m = compute_metrics(recording, Path(result.record_path) if result.record_path else None)
    grid, scores = m.pop("_last_grid"), m.pop("_last_scores")
    last = next((t for t in ("paths_scores", "grid", "map_update", "fusion_cloud", "odom_scan")
                 if result.latency_by_stamp_ms.get(t)), None)
    dropped = {n: int(s.get("dropped", 0)) for n, s in result.status.items()}
    rss = [r for samples in result.resources.values() for (_, _, r) in samples]
    metrics = {
        **args_info,
        "services": result.services, "missing": result.missing,
        "pipeline_complete": not result.missing and set(result.services) >= set(PIPELINE),
        "latency_ms": {**percentiles(result.latency_by_stamp_ms.get(last, [])),
                       "stage": f"lidar_scan->{last}" if last else None, "measured": "by sensor stamp"},
        "latency_ms_per_stage": {t: percentiles(v) for t, v in result.latency_by_stamp_ms.items()},
        "latency_ms_by_origin_attachment": {t: percentiles(v) for t, v in result.latency_ms.items()},
        "dropped": sum(dropped.values()), "dropped_per_service": dropped,
        "rejected_per_service": {n: int(s.get("rejected", 0)) for n, s in result.status.items()},
        "frames_in": dict(result.play.sent) if result.play else {}, "frames_out": dict(result.counts),
        "restarts": result.restarts, "crashed": result.crashed,
        "rss_mb_max": max(rss) if rss else None,
        "replay_s": round(result.replay_s, 2), "drain_s": round(result.drain_s, 2),
        **m,
    }
    return metrics, {"grid": grid, "scores": scores}


def summary_lines(metrics: dict, pictures: dict) -> list[str]:
    lat, seg, odo, grid, paths = (metrics["latency_ms"], metrics["segmentation"], metrics["odometry"], metrics["grid"],
                                  metrics["paths"])
    lines = [f"tta demo: scenario={metrics['scenario']} seed={metrics['seed']} services={len(metrics['services'])}/6"
             + (f" missing={','.join(metrics['missing'])}" if metrics["missing"] else "")]
    lines.append(f"  frames in={sum(metrics['frames_in'].values())} out: "
                 + " ".join(f"{t}={n}" for t, n in metrics["frames_out"].items()))
    lines.append(f"  latency {lat['stage']}: p50={lat['p50']} p95={lat['p95']} p99={lat['p99']} ms; "
                 f"dropped={metrics['dropped']}; restarts={sum(metrics['restarts'].values())}")
    lines.append(f"  segmentation Plants: IoU={seg.get('iou')} F1={seg.get('f1')} on {seg.get('points', 0)} points"
                 + (f" of {seg['scans']} scans ({seg['scans_without_spectra']} without spectra)" if seg.get("scans") else "")
                 + (f" ({seg['reason']})" if seg.get("reason") else ""))
    lines.append(f"  odometry drift={odo.get('drift_pct')}% (KITTI) end error={odo.get('end_error_pct')}% "
                 f"ATE={odo.get('ate_rmse_m')} m tilt={odo.get('tilt_deg')}° over {odo.get('distance_m')} m"
                 + (f" ({odo['reason']})" if odo.get("reason") else ""))
    lines.append(f"  grid density MAE={grid.get('density_mae_kg_m2')} kg/m² on {grid.get('cells', 0)} cells"
                 + (f" ({grid['reason']})" if grid.get("reason") else ""))
    gt = metrics.get("grid_truth") or {}
    if gt.get("cells"):
        lines.append(f"  grid vs truth (15 m): obstacle precision={gt.get('obstacle_precision')} recall={gt.get('obstacle_recall')}"
                     f" grass called obstacle={gt.get('grass_called_obstacle')} bare ground={gt.get('bare_ground_called_obstacle')}"
                     f" ground_z MAE={gt.get('ground_z_mae_m')} m"
                     + (f" walker trail={gt.get('trail_called_obstacle')}" if "trail_called_obstacle" in gt else "")
                     + (f" walker where it stands={gt.get('mover_called_obstacle')}" if "mover_called_obstacle" in gt else ""))
    if paths.get("alphas"):
        lines.append(f"  paths: chosen={paths['chosen']} alpha={paths['chosen_alpha']} of "
                     f"{len(paths['alphas'])} candidates (alpha {min(paths['alphas']):.2f}..{max(paths['alphas']):.2f})")
    else:
        lines.append(f"  paths: {paths.get('reason')}")
    lines.append("  wrote " + ", ".join([*pictures.values(), metrics["metrics_path"]]))
    return lines


def main(args: argparse.Namespace) -> int:
    from common.cli import config_from_args
    from deploy.pipeline_run import run_pipeline
    from replay.player import parse_rate

    if args.connect and len(args.connect) > 1:
        raise ValueError(f"one --connect endpoint (the demo's router listens there), not {len(args.connect)}")
    cfg = config_from_args(args)
    rate = parse_rate(args.rate)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    recording = Path(args.recording) if args.recording else scenario_recording(
        args.scenario, args.seed, args.seconds, args.cache, progress=not args.no_progress)
    if not recording.is_file():
        raise FileNotFoundError(f"recording {recording} does not exist")
    t_sim = time.monotonic() - t0
    if args.connect:
        endpoint = args.connect[0]
    else:
        import socket

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    services = [s.strip() for s in args.services.split(",") if s.strip()] if args.services else None
    print(f"tta demo: recording {recording}; router {endpoint}; logs in {out / 'logs'}", flush=True)
    try:
        result = run_pipeline(recording, out, endpoint=endpoint, robot=cfg.robot, services=services, rate=rate,
                              record_path=out / "outputs.mcap", record_topics=list(RECORDED), config_path=args.config,
                              progress=not args.no_progress)
    except RuntimeError as e:  # router or services did not come up: say so, point at the logs
        log.error("%s", e)
        return 1
    info = {"scenario": args.scenario if not args.recording else None, "seed": args.seed, "recording": str(recording),
            "rate": rate, "sim_s": round(t_sim, 1), "metrics_path": str(out / "metrics.json")}
    metrics, pics = build_metrics(result, recording, info)
    pictures = _pictures(out, pics["grid"], pics["scores"])
    metrics["pictures"] = pictures
    metrics["total_s"] = round(time.monotonic() - t0, 1)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=float))
    for line in summary_lines(metrics, pictures):
        print(line, flush=True)
    return 0 if not result.crashed else 1
