"""Density self-calibration on a scenario: ``tta bench selfcal --scenario park --seed S --json OUT``.

Generates (or reuses) the scenario with vegetation on its track, wheel slips and a commanded stop
(replay/sim/physics.py: the robot slows by the hidden true densities), drives it through the whole
pipeline plus the density estimator (real processes over Zenoh, as ``tta demo``; one sweep at a time,
:class:`LockstepFeeder`), records the estimator's
segments and estimates, and reports per vegetation class the true and learned density
(``classes: {name: {true_kg_m2, learned_kg_m2, rel_err, area_m2, confident}}``), ``rel_err_max`` over the
vegetation classes the robot drove through (>= 1 m² by the truth), the targets (classes crossed for
>= 10 m² within 0.2), ``alpha_pred_err_heldout`` {before, after} (mean |predicted − measured| alpha on the
held-out segments with the table and with the learned densities), ¬Plants unchanged and the learning
cost per pose (the estimator's own ``learn_ms_p95`` / ``learn_ms_max``: its thread's CPU time per pose).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path

import numpy as np

log = logging.getLogger("tta.bench.selfcal")

COMMON_FLAGS = ("config",)

#: the density estimator's options in this benchmark (every 4th usable segment held out)
ESTIMATOR_OPTIONS = {"holdout_every": 4}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="park", help="built-in scenario (park)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--seconds", type=float, default=40.0, help="length of the drive (s; ~50 m through vegetation)")
    p.add_argument("--cache", default="out/recordings", help="where generated recordings are kept for reuse")
    p.add_argument("--out", default="out/bench-selfcal", help="output directory (outputs.mcap, logs/)")
    p.add_argument("--fusion-method", default="model", choices=("index", "model", "safe"),
                   help="the fusion's class model (model: fitted likelihoods that tell Grass from Vegetation)")


def selfcal_recording(scenario: str, seed: int, seconds: float, cache: str | Path) -> Path:
    """The cached self-calibration recording (vegetation on the track, disturbances), made on first use."""
    from replay.sim.scenarios import SIM_VERSION, SimParams, make_scenario

    path = Path(cache) / f"{scenario}-selfcal-seed{seed}-{seconds:g}s-v{SIM_VERSION}.mcap"
    if path.is_file() and path.stat().st_size > 0:
        return path
    params = SimParams.checked(scenario=scenario, seed=seed, seconds=seconds, track_vegetation=True, disturbances=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}.mcap")
    t0 = time.monotonic()
    make_scenario(params).write(tmp)
    tmp.replace(path)
    log.info("recording_generated path=%s seconds=%.1f", path, time.monotonic() - t0)
    return path


class LockstepFeeder:
    """Publishes the recording's sensor frames one sweep at a time (every input frame of a stamp), then
    waits until the fusion has published the cloud of that sweep (or ``timeout_s``): every scan reaches the
    map however loaded the machine is, and nothing queues up until Zenoh closes a transport. The figures
    are in sensor time, so the pace does not change them. ``stats.sent``: key -> frames."""

    def __init__(self, recording: str | Path, robot: str = "r1", timeout_s: float = 20.0):
        from common.keys import Keys
        from common.recording import read_recording
        from deploy.pipeline_run import INPUT_TOPICS

        self.keys = Keys(robot)
        self.recording, self.timeout_s = recording, timeout_s
        self.wanted = [self.keys.topic(t) for t in INPUT_TOPICS]
        self.read = read_recording

    def __call__(self, session, stop):
        import threading
        from collections import Counter
        from types import SimpleNamespace

        import zenoh

        from common.codec import header
        from common.service import pack_origin

        done = {"stamp": -1}
        cv = threading.Condition()

        def on_cloud(sample) -> None:
            try:
                st = header(sample.payload.to_bytes()).stamp_ns
            except Exception:
                return
            with cv:
                done["stamp"] = max(done["stamp"], st)
                cv.notify_all()

        sub = session.declare_subscriber(self.keys.topic("fusion_cloud"), zenoh.handlers.Callback(on_cloud, indirect=False))
        pubs: dict = {}
        stats = SimpleNamespace(sent=Counter(), passes=1, late_ms_max=0.0, timeouts=0, duration_s=0.0)
        t0 = time.monotonic()
        def put(key: str, data: bytes) -> None:
            p = pubs.get(key)
            if p is None:
                p = pubs[key] = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                for _ in range(50):
                    if p.matching_status.matching:
                        break
                    time.sleep(0.1)
            p.put(data, attachment=pack_origin(time.time_ns()))
            stats.sent[key] += 1

        def flush(group: list) -> None:
            # the camera frames of a sweep first: the fusion holds a scan only hold_ms for its cube
            scans = [(k, d) for k, d in group if k.endswith("/lidar/scan")]
            for k, d in group:
                if not k.endswith("/lidar/scan"):
                    put(k, d)
            for k, d in scans:
                put(k, d)
                stamp = header(d).stamp_ns
                with cv:
                    if not cv.wait_for(lambda s=stamp: done["stamp"] >= s, self.timeout_s):
                        stats.timeouts += 1

        try:
            group: list = []
            t_group = None
            for m in self.read(self.recording, self.wanted):
                if stop.is_set():
                    break
                if t_group is not None and m.log_time_ns != t_group:
                    flush(group)
                    group = []
                t_group = m.log_time_ns
                group.append((m.key, m.data))
            if group and not stop.is_set():
                flush(group)
        finally:
            stats.duration_s = time.monotonic() - t0
            stats.sent = dict(stats.sent)
            for p in pubs.values():
                p.undeclare()
            sub.undeclare()
        return stats


def evaluate(physics: dict, table: dict[str, float], plants: list[str], segments: list, estimate, mass_kg: float) -> dict:
    """The benchmark's figures from the truth (``physics`` of truth/scene), the class table, the recorded
    DensitySegment frames and the last DensityEstimate (module docstring)."""
    true = physics["true_density_kg_m2"]
    area_truth = physics.get("vegetation_area_m2", {})
    names = list(estimate.class_names)
    learned = dict(zip(names, estimate.density_kg_m2.tolist(), strict=True))
    classes = {}
    for i, n in enumerate(names):
        if n not in plants:
            continue
        rel = abs(learned[n] - true[n]) / true[n]
        classes[n] = {"true_kg_m2": round(true[n], 3), "learned_kg_m2": round(learned[n], 3),
                      "table_kg_m2": table[n], "rel_err": round(rel, 4), "sd_kg_m2": round(float(estimate.sd_kg_m2[i]), 3),
                      "area_m2": round(float(estimate.area_m2[i]), 2), "area_truth_m2": round(area_truth.get(n, 0.0), 2),
                      "confident": bool(estimate.confident[i])}
    driven = [n for n in classes if classes[n]["area_truth_m2"] >= 1.0]
    crossed = [n for n in classes if classes[n]["area_truth_m2"] >= 10.0]
    d_table = np.array([table[n] for n in names])
    d_learned = estimate.density_kg_m2
    held = [s for s in segments if s.reason == "heldout"]
    before = [abs(np.exp(-float(d_table @ s.area_m2) / mass_kg) - s.alpha) for s in held]
    after = [abs(np.exp(-float(d_learned @ s.area_m2) / mass_kg) - s.alpha) for s in held]
    reasons: dict[str, int] = {}
    for s in segments:
        reasons[s.reason or "used"] = reasons.get(s.reason or "used", 0) + 1
    err_b = float(np.mean(before)) if before else None
    err_a = float(np.mean(after)) if after else None
    non_plants = {n: learned[n] for n in names if n not in plants}
    return {
        "classes": classes,
        "rel_err_max": round(max(classes[n]["rel_err"] for n in driven), 4) if driven else None,
        "alpha_pred_err_heldout": {"before": round(err_b, 5) if err_b is not None else None,
                                   "after": round(err_a, 5) if err_a is not None else None,
                                   "segments": len(held)},
        "non_plants_unchanged": all(abs(non_plants[n] - table[n]) < 1e-9 for n in non_plants),
        "segments": reasons,
        "targets": {"classes_crossed_10m2": crossed,
                    "rel_err_le_0.2": all(classes[n]["rel_err"] <= 0.2 for n in crossed) if crossed else None,
                    "alpha_err_halved": (err_a <= 0.5 * err_b) if before else None},
    }


def by_truth_kind(recording, keys, desc: dict, segments: list, T_base_lidar: np.ndarray, length_m: float,
                  width_m: float) -> dict:
    """What the grid and the estimator said under the footprint, per TRUE vegetation kind (tall grass, crop
    rows, bushes): each segment is put to the kind under most of its true vegetation footprint (the truth grid
    at the true body poses of the segment, the kind from the track's ``track_vegetation`` regions by arc
    length; ``mixed`` when no kind holds 70 % of it, ``none`` without vegetation), then per kind the sums of the
    true class areas, of the grid's raised class areas (``raised_m2``: the ``class`` layer), of the estimator's
    class areas (after borrowing) and of its other / unknown areas (time-mean footprint m², summed)."""
    from common.codec import decode
    from common.frames import Grid, Pose
    from common.recording import read_recording

    truth, poses = None, []
    for m in read_recording(recording, [keys.topic("truth_grid"), keys.topic("truth_pose")]):
        if m.key == keys.topic("truth_grid"):
            truth = decode(m.data, Grid)
        else:
            f = decode(m.data, Pose)
            poses.append((f.stamp_ns, f.T_world_lidar @ np.linalg.inv(T_base_lidar)))
    regions = desc.get("layout", {}).get("regions", {}).get("track_vegetation", [])
    if truth is None or not poses or not regions:
        return {}
    return kind_table(truth, poses, np.asarray(desc["path_xy"], np.float64), regions, segments, length_m, width_m)


def kind_table(truth, poses: list, path: np.ndarray, regions: list[dict], segments: list, length_m: float,
               width_m: float) -> dict:
    """:func:`by_truth_kind` from the truth grid (``class`` layer), the true body poses [(stamp_ns, T_world_base)],
    the track's centre line ``path`` (P, 2) (arc length from its first point) and its vegetation ``regions``."""
    from services.density_estimator.segments import footprint_points

    t = np.array([p[0] for p in poses], np.int64)
    s_path = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]
    names = list(segments[0].class_names) if segments else []
    fp = footprint_points(length_m, width_m)
    per = length_m * width_m / len(fp)
    H, W = truth.shape
    out: dict = {}
    for sg in segments:
        sel = np.flatnonzero((t >= sg.t0_ns) & (t <= sg.stamp_ns))
        if not len(sel):
            continue
        T = np.stack([poses[i][1] for i in sel])
        yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])[:, None]
        wx = T[:, 0, 3:4] + np.cos(yaw) * fp[:, 0] - np.sin(yaw) * fp[:, 1]
        wy = T[:, 1, 3:4] + np.sin(yaw) * fp[:, 0] + np.cos(yaw) * fp[:, 1]
        c = np.clip(np.floor((wx - truth.origin_xy[0]) / truth.resolution_m).astype(np.int64), 0, W - 1)
        r = np.clip(np.floor((wy - truth.origin_xy[1]) / truth.resolution_m).astype(np.int64), 0, H - 1)
        tc = truth.layers["class"][r, c].astype(np.int64).ravel()
        d2 = (wx.ravel()[:, None] - path[None, :, 0]) ** 2 + (wy.ravel()[:, None] - path[None, :, 1]) ** 2
        sp = s_path[np.argmin(d2, axis=1)]
        kind = np.full(sp.shape, "none", object)
        for g in regions:
            a, b = g["s_m"]
            kind[(sp >= a - 0.5) & (sp <= b + 0.5)] = g["kind"]
        veg = (tc >= 0) & np.isin(tc, [names.index(n) for n in ("Grass", "Vegetation") if n in names])
        kinds, counts = np.unique(kind[veg], return_counts=True) if veg.any() else (np.array([]), np.array([]))
        k = "none" if not veg.any() else (str(kinds[np.argmax(counts)]) if counts.max() >= 0.7 * counts.sum() else "mixed")
        e = out.setdefault(k, {"segments": 0, "used": 0, "truth_m2": {}, "grid_raised_m2": {}, "estimator_m2": {},
                               "other_m2": 0.0, "unknown_m2": 0.0})
        e["segments"] += 1
        e["used"] += int(sg.used)
        e.setdefault("reasons", {})
        e["reasons"][sg.reason or "used"] = e["reasons"].get(sg.reason or "used", 0) + 1
        n_p = len(sel)
        for ci in np.unique(tc[veg]):
            e["truth_m2"][names[ci]] = e["truth_m2"].get(names[ci], 0.0) + float(np.sum(tc == ci)) * per / n_p
        for ci, n in enumerate(names):
            if sg.raised_m2 is not None and sg.raised_m2[ci] > 0:
                e["grid_raised_m2"][n] = e["grid_raised_m2"].get(n, 0.0) + float(sg.raised_m2[ci])
            if sg.area_m2[ci] > 0:
                e["estimator_m2"][n] = e["estimator_m2"].get(n, 0.0) + float(sg.area_m2[ci])
        e["other_m2"] += sg.other_area_m2
        e["unknown_m2"] += sg.unknown_area_m2
    for e in out.values():
        for key in ("truth_m2", "grid_raised_m2", "estimator_m2"):
            e[key] = {n: round(v, 2) for n, v in e[key].items()}
        e["other_m2"], e["unknown_m2"] = round(e["other_m2"], 2), round(e["unknown_m2"], 2)
    return out


def main(args: argparse.Namespace) -> int:
    import socket

    from common.bench_report import write_json
    from common.cli import config_from_args
    from common.codec import decode
    from common.config import PLANTS
    from common.frames import DensityEstimate, DensitySegment, SceneDescription
    from common.keys import Keys
    from common.recording import read_recording
    from deploy.graph import PIPELINE
    from deploy.pipeline_run import run_pipeline

    cfg = config_from_args(args)
    t0 = time.monotonic()
    recording = selfcal_recording(args.scenario, args.seed, args.seconds, args.cache)
    gen_s = time.monotonic() - t0
    keys = Keys(cfg.robot)
    desc = next(json.loads(decode(m.data, SceneDescription).json_text) for m in read_recording(recording)
                if m.key == keys.topic("truth_scene"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    options = dict(cfg.services)
    options["density_estimator"] = {**ESTIMATOR_OPTIONS, **options.get("density_estimator", {})}
    options["fusion"] = {"method": args.fusion_method, **options.get("fusion", {})}
    out = Path(args.out)
    rec_path = out / "outputs.mcap"
    print(f"bench selfcal: {recording} ({gen_s:.0f} s to make or find); logs in {out}/logs", flush=True)
    try:
        r = run_pipeline(recording, out, endpoint=endpoint, robot=cfg.robot,
                         services=[*PIPELINE, "density_estimator"], record_path=rec_path,
                         feed=LockstepFeeder(recording, cfg.robot),
                         record_topics=["density_segments", "density_estimate", "odom_pose"], service_options=options,
                         observe_topics=["density_segments"], progress=False, drain_idle_s=3.0)
    except RuntimeError as e:
        log.error("%s", e)
        return 1
    segments, estimate = [], None
    for m in read_recording(rec_path):
        if m.key == keys.topic("density_segments"):
            segments.append(decode(m.data, DensitySegment))
        elif m.key == keys.topic("density_estimate"):
            e = decode(m.data, DensityEstimate)
            if estimate is None or e.seq > estimate.seq:
                estimate = e
    if estimate is None:
        print("bench selfcal: the density estimator published no estimate", flush=True)
        return 1
    table = {c.name: c.density_kg_m2 for c in cfg.classes}
    plants = [c.name for c in cfg.classes if c.macro == PLANTS]
    res = evaluate(desc["physics"], table, plants, segments, estimate, cfg.robot_profile.mass_kg)
    res["by_truth_kind"] = by_truth_kind(recording, keys, desc, segments, cfg.robot_profile.T_base_lidar(),
                                         cfg.robot_profile.length_m, cfg.robot_profile.width_m)
    st = r.status.get("density_estimator", {}).get("extra", {})
    res.update({"scenario": args.scenario, "seed": args.seed, "seconds": args.seconds, "recording": str(recording),
                "fusion_method": args.fusion_method, "driven_m": round(desc["physics"].get("driven_m", 0.0), 2),
                "feed": {"timeouts": r.play.timeouts, "seconds": round(r.play.duration_s, 1)},
                "learn_ms_per_pose": {"p95": st.get("learn_ms_p95"), "max": st.get("learn_ms_max")},
                "estimator_status": st, "restarts": r.restarts, "crashed": r.crashed})
    for n, c in res["classes"].items():
        print(f"  {n:<11} true={c['true_kg_m2']:7.2f} learned={c['learned_kg_m2']:7.2f} kg/m² rel_err={c['rel_err']:.3f} "
              f"sd={c['sd_kg_m2']:.2f} area={c['area_m2']:.1f} m² (truth {c['area_truth_m2']:.1f}) "
              f"confident={c['confident']}", flush=True)
    a = res["alpha_pred_err_heldout"]
    print(f"  rel_err_max={res['rel_err_max']} alpha_pred_err_heldout before={a['before']} after={a['after']} "
          f"({a['segments']} segments) non_plants_unchanged={res['non_plants_unchanged']} "
          f"learn_ms_per_pose p95={st.get('learn_ms_p95')} max={st.get('learn_ms_max')} segments={res['segments']}",
          flush=True)
    for k, e in res["by_truth_kind"].items():
        print(f"  truth {k:<10} segments={e['segments']} {e.get('reasons')} truth={e['truth_m2']} grid class={e['grid_raised_m2']} "
              f"estimator={e['estimator_m2']} other={e['other_m2']} unknown={e['unknown_m2']}", flush=True)
    write_json(args.json, res)
    return 0
