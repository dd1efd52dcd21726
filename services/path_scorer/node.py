"""``tta run path_scorer``: grid + paths/candidates → paths/scores, plus the paths/score queryable.

Inputs (latest-only): ``grid`` (tta.Grid/1, needs a ``density_kg_m2`` layer) and
``paths_candidates`` (tta.PathCandidates/1, world frame). Every new grid and every new set of
candidates is scored and published as ``paths/scores`` (tta.PathScores/1: alpha, swept mass,
length, chosen, the paths echoed). When no candidates arrived within ``candidates_timeout_s`` the
built-in ones from the grid's robot pose are used: ``builtin=fan`` (the paper's seven arcs,
default) or ``builtin=lattice`` (``lattice_n`` two-stage arcs), ``builtin_length_m``,
``builtin_poses``. Options: services/path_scorer/options.py (``tta run path_scorer --help``).

Queryable ``tta/<robot>/paths/score``: the query payload is an encoded PathCandidates; the reply is
its PathScores on the latest grid (an error reply for no grid, bad payload or bad paths).

Staleness: every PathScores says how old the grid's sensor data was when it was scored
(``grid_age_ms``, from the origin wall clock the runtime carries with the grid) and is marked
``stale`` when that is over ``stale_after_ms`` (default 500): a stalled grid publisher, or a chain
too far behind, still yields scores for fresh candidates, but a planner can tell.

The robot profile (mass, footprint) is the candidates' ``robot_profile``; built-in candidates use the
config's ``robot_profile``. Cells outside the grid count as ``unknown_kg_m2`` (default: the mass).
Candidates that cannot be scored (empty, < 2 poses, zero length without yaw) are rejected and
counted (``rejected``), with one WARNING line.

The obstacle veto (``veto_kg_m2``, default :data:`common.config.OBSTACLE_KG_M2`; scoring.py): a
candidate sweeping an obstacle cell is never chosen (``PathScores.obstacle_cells``); status counts
the candidates ``blocked`` and the scores with every candidate blocked (``none_chosen``).
"""
from __future__ import annotations

import math
import time

import numpy as np

from common.codec import FrameError, decode
from common.config import TtaConfig
from common.frames import Grid, PathCandidates, PathScores, RobotProfile
from common.service import Input, Output, QueryError, Service
from services.path_scorer.candidates import lattice, paper_fan
from services.path_scorer.options import Options
from services.path_scorer.scoring import Scores, obstacle_prefix, score_paths, warm_up
from services.path_scorer.swept import prefix_sums


class PathScorer(Service):
    name = "path_scorer"
    options_model = Options

    def __init__(self, cfg: TtaConfig, options: dict | None = None):
        super().__init__(cfg, options)
        o = self.options
        self.inputs = {"grid": Input("grid", Grid, mode="latest"),
                       "paths_candidates": Input("paths_candidates", PathCandidates, mode="latest")}
        self.outputs = {"paths_scores": Output("paths_scores")}
        self.queryables = {"paths_score": "paths_score"}
        self.unknown = o.unknown_kg_m2
        self.candidates_timeout_s = o.candidates_timeout_s
        self.builtin = o.builtin
        self.builtin_length_m = o.builtin_length_m
        self.builtin_poses = o.builtin_poses
        self.lattice_n = o.lattice_n
        self.stale_after_ms = o.stale_after_ms
        self.veto_kg_m2 = o.veto_kg_m2
        self.grid: Grid | None = None
        self.grid_origin_ns = 0  # wall clock when the grid's newest sensor data entered the pipeline
        self.stale_out = 0
        self.prefix: np.ndarray | None = None
        self.veto_prefix: np.ndarray | None = None
        self.blocked_out = 0     # candidates blocked by the veto, over every score
        self.none_chosen = 0     # scores where every candidate was blocked (chosen −1)
        self.candidates: PathCandidates | None = None
        self.candidates_t = 0.0
        self.seq = 0
        self.scored = 0
        self.builtin_used = 0
        self.score_ms_last = 0.0

    # --- scoring --------------------------------------------------------------------------------
    def _unknown(self, profile: RobotProfile) -> float:
        return float(self.unknown)  # the option, default the config's robot mass (options.py)

    def _score(self, paths: np.ndarray, n_poses, profile: RobotProfile) -> Scores:
        g = self.grid
        unknown = self._unknown(profile)
        if self.prefix is None:
            self.prefix = prefix_sums(g.layers["density_kg_m2"], unknown)
        if self.veto_kg_m2 is not None and self.veto_prefix is None:
            self.veto_prefix = obstacle_prefix(g.layers["density_kg_m2"], self.veto_kg_m2)
        t0 = time.perf_counter()
        sc = score_paths(paths, n_poses, g.layers["density_kg_m2"], g.origin_xy, g.resolution_m, profile,
                         unknown_kg_m2=unknown, prefix=self.prefix, veto_kg_m2=self.veto_kg_m2,
                         veto_prefix=self.veto_prefix)
        self.score_ms_last = (time.perf_counter() - t0) * 1e3
        self.scored += 1
        if sc.obstacle_cells is not None:
            self.blocked_out += int((sc.obstacle_cells > 0).sum())
            self.none_chosen += sc.chosen < 0
        return sc

    def _grid_age_ms(self) -> float:
        return max(0.0, (time.time_ns() - self.grid_origin_ns) / 1e6) if self.grid_origin_ns else 0.0

    def _frame(self, sc: Scores, paths: np.ndarray, cand_seq: int, stamp_ns: int) -> PathScores:
        age = self._grid_age_ms()
        stale = age > self.stale_after_ms
        self.stale_out += stale
        f = PathScores(stale=stale, grid_age_ms=round(age, 3), robot=self.cfg.robot, seq=self.seq, stamp_ns=stamp_ns, frame_id="world", alpha=sc.alpha,
                       swept_mass_kg=sc.swept_mass_kg, length_m=sc.length_m, chosen=sc.chosen,
                       obstacle_cells=None if sc.obstacle_cells is None else sc.obstacle_cells.astype(np.int32),
                       paths=np.ascontiguousarray(paths, np.float64), candidates_seq=cand_seq,
                       grid_seq=self.grid.seq if self.grid is not None else -1)
        self.seq += 1
        return f

    def _builtin(self) -> np.ndarray:
        # the grid carries the LiDAR's (x, y, yaw); the fan starts at base_link, the body centre
        x, y, yaw = self.grid.robot_xy_yaw
        dx, dy = self.cfg.robot_profile.lidar_xyz_m[:2]
        x, y = x - math.cos(yaw) * dx + math.sin(yaw) * dy, y - math.sin(yaw) * dx - math.cos(yaw) * dy
        if self.builtin == "lattice":
            return lattice(x, y, yaw, self.lattice_n, self.builtin_length_m, self.builtin_poses)
        return paper_fan(x, y, yaw, self.builtin_length_m, self.builtin_poses)

    def _score_candidates(self, c: PathCandidates) -> PathScores:
        try:
            sc = self._score(c.paths, c.n_poses, c.robot_profile)
        except ValueError as e:
            raise FrameError(c.schema_id, "paths", str(e)) from None
        return self._frame(sc, c.paths, c.seq, max(c.stamp_ns, self.grid.stamp_ns))

    # --- runtime hooks --------------------------------------------------------------------------
    def on_frame(self, input_name: str, frame) -> None:
        if input_name == "grid":
            if "density_kg_m2" not in frame.layers:
                raise FrameError(frame.schema_id, "layers", f"no density_kg_m2 layer (has {','.join(frame.layers) or 'none'})")
            self.grid = frame
            # the origin the runtime carries (the scan's entry wall clock); none (a foreign put): now
            self.grid_origin_ns = self._origin_ns or time.time_ns()
            self.prefix = self.veto_prefix = None
            fresh = self.candidates is not None and time.monotonic() - self.candidates_t < self.candidates_timeout_s
            if fresh:
                self.publish("paths_scores", self._score_candidates(self.candidates))
            else:
                paths = self._builtin()
                sc = self._score(paths, None, self.cfg.robot_profile)
                self.builtin_used += 1
                self.publish("paths_scores", self._frame(sc, paths, -1, frame.stamp_ns))
            return
        self.candidates, self.candidates_t = None, 0.0
        if self.grid is None:
            self.candidates, self.candidates_t = frame, time.monotonic()  # scored when a grid comes
            return
        out = self._score_candidates(frame)  # raises FrameError (counted) for paths we cannot score
        self.candidates, self.candidates_t = frame, time.monotonic()
        self.publish("paths_scores", out)

    def on_query(self, name: str, params: dict[str, str], payload: bytes | None) -> PathScores:
        if self.grid is None:
            raise QueryError("no grid yet: the path scorer has not received a grid")
        if not payload:
            raise QueryError("query payload must be an encoded tta.PathCandidates/1 frame")
        try:
            c = decode(payload, PathCandidates, robot=self.cfg.robot)
        except FrameError as e:
            raise QueryError(str(e)) from None
        try:
            sc = self._score(c.paths, c.n_poses, c.robot_profile)
        except ValueError as e:
            raise QueryError(f"{c.schema_id}.paths: {e}") from None
        return self._frame(sc, c.paths, c.seq, max(c.stamp_ns, self.grid.stamp_ns))

    def setup(self) -> None:
        self.warm_in_background(warm_up)  # the span kernel (scoring.warm_up)
        # a (re)started scorer starts from the latest grid, not from nothing until the next one
        payload = self.query("grid", timeout_s=2.0)
        if payload is not None:
            try:
                g = decode(payload, Grid, robot=self.cfg.robot)
                if "density_kg_m2" in g.layers:
                    self.grid = g
                    self.grid_origin_ns = time.time_ns()  # a query reply carries no origin: its age from now
                    self.log.info("grid_loaded service=%s grid_seq=%d", self.name, g.seq)
            except FrameError as e:
                self.log.warning("grid_query_bad_reply service=%s field=%s reason=%s", self.name, e.field, e.reason)

    def status_extra(self) -> dict:
        return {"scored": self.scored, "builtin_used": self.builtin_used, "score_ms_last": round(self.score_ms_last, 3),
                "stale": self.stale_out, "blocked": self.blocked_out, "none_chosen": self.none_chosen,
                "grid_age_ms": round(self._grid_age_ms(), 1),
                "grid_seq": self.grid.seq if self.grid is not None else -1}


def make_service(cfg: TtaConfig, options: dict | None = None) -> PathScorer:
    return PathScorer(cfg, options)
