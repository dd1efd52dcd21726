"""``tta run density_estimator``: odometry poses + commanded velocity + grid → learned class densities.

Inputs: ``odom_pose`` (tta.Pose/1, FIFO: every pose counts), ``cmd_vel`` (tta.Twist/1, FIFO; the forward
speed ``linear_m_s[0]`` holds until the next one), ``grid`` (tta.Grid/1, latest; needs ``class``,
``density_kg_m2`` and ``known`` layers). Every ``segment_s`` of poses becomes a drive segment, measured once a grid of its end time
has come (or ``grid_wait_s`` later with the latest grid)
(services/density_estimator/segments.py): measured alpha and the class areas under the footprint
(config ``robot_profile``), published on ``density/segments`` (tta.DensitySegment/1); a usable one updates
the estimate (services/density_estimator/core.py), published on ``density/estimate``
(tta.DensityEstimate/1) after each update and once a second. With ``data_dir`` the estimate is saved
(``density_estimate.json``, atomically) and loaded at start unless ``reset``; ``freeze`` learns nothing.
Options: services/density_estimator/options.py. Only the vegetation (Plants) classes of the config's
table adapt; the others keep their configured densities.
"""
from __future__ import annotations

import collections
import json
import math
import os
import time
from pathlib import Path

import numpy as np

from common.codec import FrameError
from common.config import PLANTS, TtaConfig
from common.frames import DensityEstimate, DensitySegment, Grid, Pose, Twist
from common.geometry import yaw_of
from common.service import Input, Output, Service
from services.density_estimator.core import DensityEstimator, EstimatorSettings, Segment
from services.density_estimator.options import Options
from services.density_estimator.segments import SegmentCutter, footprint_areas, raised_by_class

STATE_FILE = "density_estimate.json"
_NEEDED = ("class", "density_kg_m2", "known")


class DensityEstimatorService(Service):
    name = "density_estimator"
    options_model = Options
    tick_hz = 1.0

    def __init__(self, cfg: TtaConfig, options: dict | None = None):
        super().__init__(cfg, options)
        o = self.options
        self.inputs = {"odom_pose": Input("odom_pose", Pose, mode="fifo", depth=256),
                       "cmd_vel": Input("cmd_vel", Twist, mode="fifo", depth=256),
                       "grid": Input("grid", Grid, mode="latest")}
        self.outputs = {"density_segments": Output("density_segments"), "density_estimate": Output("density_estimate")}
        names = [c.name for c in cfg.classes]
        settings = EstimatorSettings(
            mass_kg=cfg.robot_profile.mass_kg, prior_sd_kg_m2=o.prior_sd_kg_m2, meas_sd_kg=o.meas_sd_kg,
            min_kg_m2=o.min_kg_m2, max_kg_m2=o.max_kg_m2, gate_sigma=o.gate_sigma, gate_after=o.gate_after,
            max_step_frac=o.max_step_frac, min_area_m2=o.min_area_m2, confident_rel_sd=o.confident_rel_sd,
            min_cmd_m_s=o.min_cmd_m_s, max_cmd_change=o.max_cmd_change, alpha_min=o.alpha_min,
            alpha_max=o.alpha_max, max_other_frac=o.max_other_frac)
        self.est = DensityEstimator(names, [c.density_kg_m2 for c in cfg.classes],
                                    [c.macro == PLANTS for c in cfg.classes], settings)
        self.cutter = SegmentCutter(o.segment_s, chord_s=o.speed_chord_s)
        self.rp = cfg.robot_profile
        self.T_lidar_base = np.linalg.inv(cfg.robot_profile.T_base_lidar())
        self.grid: Grid | None = None
        self.pending: collections.deque = collections.deque()  # raw segments waiting for a grid of their time
        self.seq = self.est_seq = 0
        self.usable = 0
        self.last_stamp = 0
        self.learn_ms = collections.deque(maxlen=1000)
        self.reasons: dict[str, int] = {}
        self.borrowed_m2 = 0.0  # footprint area (m², time mean, summed over segments) that borrowed its class
        self.path = Path(o.data_dir) / STATE_FILE if o.data_dir else None
        self._saved_t = 0.0
        self._dirty = False

    # --- persistence ------------------------------------------------------------------------------
    def setup(self) -> None:
        if self.path is not None and self.path.is_file() and not self.options.reset:
            try:
                ok = self.est.load(json.loads(self.path.read_text()))
            except (OSError, ValueError, KeyError, TypeError) as e:
                ok = False
                self.log.warning("estimate_unreadable service=%s path=%s error=%r", self.name, self.path, e)
            self.log.info("estimate_%s service=%s path=%s used=%d", "loaded" if ok else "not_loaded_other_table",
                          self.name, self.path, self.est.used)
        self.est.frozen = self.options.freeze or False

    def save(self, force: bool = False) -> None:
        if self.path is None or not self._dirty or (not force and time.monotonic() - self._saved_t < self.options.save_every_s):
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(json.dumps(self.est.state(), indent=1))
        os.replace(tmp, self.path)
        self._saved_t, self._dirty = time.monotonic(), False

    def close(self) -> None:
        self.save(force=True)

    # --- frames -----------------------------------------------------------------------------------
    def on_frame(self, input_name: str, frame) -> None:
        if input_name == "grid":
            missing = [k for k in _NEEDED if k not in frame.layers]
            if missing:
                raise FrameError(frame.schema_id, "layers", f"no {','.join(missing)} layer")
            self.grid = frame
            while self.pending and self.pending[0].t1_ns <= frame.stamp_ns:
                self._segment(self.pending.popleft())
            return
        if input_name == "cmd_vel":
            self.cutter.command(frame.stamp_ns, float(frame.linear_m_s[0]))
            return
        t0 = time.thread_time()  # the learning's CPU, not a preemption on a loaded machine
        T = frame.T_world_base if frame.T_world_base is not None else frame.T_world_lidar @ self.T_lidar_base
        raw = self.cutter.pose(frame.stamp_ns, np.array([T[0, 3], T[1, 3], yaw_of(T)]))
        if raw is not None:  # measured once the grid holds the map data of its time (the grid lags the poses)
            self.pending.append(raw)
        while self.pending and self.grid is not None and self.pending[0].t1_ns <= self.grid.stamp_ns:
            self._segment(self.pending.popleft())  # the latest grid already holds the map data of its time
        while self.pending and (frame.stamp_ns - self.pending[0].t1_ns) * 1e-9 > self.options.grid_wait_s:
            self._segment(self.pending.popleft())
        self.learn_ms.append((time.thread_time() - t0) * 1e3)

    def _segment(self, raw) -> None:
        est, rp = self.est, self.rp
        n = len(est.class_names)
        if self.grid is None:
            area, other, unknown, reason = np.zeros(n), 0.0, 0.0, "no_grid"
            raised, pp = None, None
        else:
            g = self.grid.layers
            lent: list = []
            area, other, unknown = footprint_areas(g["class"], g["density_kg_m2"], g["known"], self.grid.origin_xy,
                                          self.grid.resolution_m, raw.poses_xy_yaw, est.adapt, rp.length_m, rp.width_m,
                                          g.get("classified"), self.options.fill_radius_m, self.options.fill_max_kg_m2,
                                          lent)
            self.borrowed_m2 += lent[0] if lent else 0.0
            raised, pp = raised_by_class(g["class"], g["density_kg_m2"], g["known"], g.get("p_plants"),
                                         self.grid.origin_xy, self.grid.resolution_m, raw.poses_xy_yaw, n,
                                         rp.length_m, rp.width_m)
            pp = pp if math.isfinite(pp) else None
            reason = ""
        seg = Segment(area, other, raw.v_cmd_m_s, raw.v_meas_m_s, raw.cmd_change, raw.length_m, rp.length_m, rp.width_m)
        if not reason:
            reason = est.check(seg)
        if not reason and self.options.holdout_every:
            self.usable += 1
            if self.usable % self.options.holdout_every == 0:
                reason = "heldout"
        if not reason:
            reason = est.update(seg)
            if not reason:
                self._dirty = True
        elif reason != "heldout":
            est.rejected[reason] = est.rejected.get(reason, 0) + 1
        self.reasons[reason or "used"] = self.reasons.get(reason or "used", 0) + 1
        alpha = seg.alpha if math.isfinite(seg.alpha) else 0.0
        self.publish("density_segments", DensitySegment(
            robot=self.cfg.robot, seq=self.seq, stamp_ns=raw.t1_ns, frame_id="world", t0_ns=raw.t0_ns,
            class_names=est.class_names, area_m2=area, other_area_m2=float(other), unknown_area_m2=float(unknown), raised_m2=raised, p_plants_raised=pp, alpha=max(alpha, 0.0),
            v_cmd_m_s=raw.v_cmd_m_s if math.isfinite(raw.v_cmd_m_s) else 0.0, v_meas_m_s=raw.v_meas_m_s,
            length_m=raw.length_m, used=not reason, reason=reason))
        self.seq += 1
        self.last_stamp = raw.t1_ns
        if not reason:
            self._publish_estimate()
            self.save()

    def _publish_estimate(self) -> None:
        e = self.est
        self.publish("density_estimate", DensityEstimate(
            robot=self.cfg.robot, seq=self.est_seq, stamp_ns=self.last_stamp, frame_id="world",
            class_names=e.class_names, density_kg_m2=e.densities(), sd_kg_m2=e.sd(), table_kg_m2=e.table,
            area_m2=e.areas(), confident=e.confident().astype(np.uint8), segments_used=e.used,
            segments_rejected=sum(e.rejected.values()), frozen=e.frozen))
        self.est_seq += 1

    def on_tick(self) -> None:
        self._publish_estimate()
        self.save()

    def status_extra(self) -> dict:
        ms = np.fromiter(self.learn_ms, float) if self.learn_ms else np.zeros(1)
        return {"segments": dict(self.reasons), "used": self.est.used, "frozen": self.est.frozen,
                "density_kg_m2": dict(zip(self.est.class_names, np.round(self.est.densities(), 3).tolist(), strict=True)),
                "learn_ms_p95": round(float(np.percentile(ms, 95)), 4), "learn_ms_max": round(float(ms.max()), 4),
                "pose_gaps": self.cutter.dropped, "borrowed_m2": round(self.borrowed_m2, 3), "data_dir": str(self.path.parent) if self.path else None}


def make_service(cfg: TtaConfig, options: dict | None = None) -> DensityEstimatorService:
    return DensityEstimatorService(cfg, options)
