"""Scenario registry for ``tta sim``: ``SCENARIOS[name](params) -> Scenario``.

A scenario factory validates its parameters and builds everything it needs (scene, trajectory,
camera profile) WITHOUT writing anything, raising ValueError / FileNotFoundError with a clear
message on bad input; the returned object's ``write(path) -> dict`` then writes the recording
(``preview(png)`` draws a picture, optional). ``tta sim`` writes to a temporary file renamed at the
end, so a failure never leaves a partial recording.

The ``park`` recording (:class:`ParkScenario`), per LiDAR sweep k at ``stamp_ns = start_ns + k/rate``:
``cmd/vel`` (Twist, the commanded velocity), ``truth/pose`` (Pose, true T_world_lidar at the sweep start), ``lidar/scan`` (LidarScan),
``truth/labels`` (PointLabels, scan_seq = k), ``camera/raw`` + ``camera/rgb`` (replay.sim.camera,
same seq and stamp); once at the start: ``truth/scene`` (SceneDescription JSON) and ``truth/grid``
(Grid: density_kg_m2, class, max_height, known, ground_z, ground_class at 0.1 m).
"""
from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from common.config import CLASS_NAMES, PAPER_CLASSES
from common.frames import Frame, Grid, ImuSample, LidarScan, PointLabels, Pose, SceneDescription, Twist
from common.geometry import yaw_of
from common.keys import DEFAULT_ROBOT, Keys, check_robot

log = logging.getLogger("tta.sim")

#: bumped when a scenario's content changes (the demo's recording cache is keyed by it)
SIM_VERSION = 5

#: sensor time of the first sweep (2025-01-01T00:00:00Z), ns; fixed so recordings are reproducible
START_NS = 1_735_689_600_000_000_000


class SimParams(BaseModel):
    """Everything ``tta sim`` can change; validated before anything is built or written."""

    model_config = ConfigDict(extra="forbid")
    scenario: str = "park"
    seconds: float = Field(default=20.0, gt=0, le=600)
    seed: int = Field(default=7, ge=0, lt=2**63)
    speed_m_s: float = Field(default=1.5, gt=0, le=3.0)
    robot: str = DEFAULT_ROBOT
    lidar_rate_hz: float = Field(default=10.0, gt=0, le=20)
    lidar_columns: int | None = Field(default=None, ge=1, le=20000)  # default: 20 000 / rate (0.18° at 10 Hz)
    camera: bool = True
    #: a pedestrian walks across the track ahead of the robot (park); its trail must leave the map
    walker: bool = True
    #: drive physics (replay/sim/physics.py): the robot slows where its footprint pushes through
    #: vegetation (hidden true densities per class, recorded in truth/scene) and its speed is noisy
    physics: bool = True
    #: park: vegetation ON the track (tall grass, crop rows, bushes) for the robot to drive through
    track_vegetation: bool = False
    #: two wheel-slip moments and a commanded stop in the drive (what a density estimator must reject)
    disturbances: bool = False
    #: camera frames per second (None: one per LiDAR sweep, same stamp); must divide the LiDAR rate:
    #: the camera fires with every k-th sweep (a CMS-V at 10 Hz beside an XT-32 at 20 Hz: k = 2)
    camera_rate_hz: float | None = Field(default=None, gt=0, le=20)
    camera_profile: str | None = None
    #: IMU samples per second on ext/imu (on the body, imu_link = base_link; 0: no IMU)
    imu_rate_hz: float = Field(default=100.0, ge=0, le=1000)
    camera_hfov_deg: float | None = Field(default=None, gt=0, lt=180)
    truth_resolution_m: float = Field(default=0.1, gt=0, le=2.0)
    robot_height_m: float = Field(default=1.0, gt=0)
    start_ns: int = Field(default=START_NS, ge=0)

    @field_validator("robot")
    @classmethod
    def _robot(cls, v: str) -> str:
        return check_robot(v)

    @field_validator("camera_rate_hz")
    @classmethod
    def _camera_rate(cls, v: float | None, info) -> float | None:
        lidar = info.data.get("lidar_rate_hz", cls.model_fields["lidar_rate_hz"].default)
        if v is not None and (v > lidar or abs(lidar / v - round(lidar / v)) > 1e-6):
            raise ValueError(f"must divide the LiDAR rate {lidar:g} Hz (one camera frame every k-th sweep)")
        return v

    @property
    def camera_every(self) -> int:
        """The camera fires with every ``camera_every``-th LiDAR sweep."""
        return 1 if self.camera_rate_hz is None else int(round(self.lidar_rate_hz / self.camera_rate_hz))

    @property
    def columns(self) -> int:
        return self.lidar_columns or int(round(20000 / self.lidar_rate_hz))

    @classmethod
    def checked(cls, **kw) -> SimParams:
        """Validated params; a ValueError naming the bad parameter instead of pydantic's dump."""
        try:
            return cls(**kw)
        except ValidationError as e:
            first = e.errors(include_url=False)[0]
            name = ".".join(str(p) for p in first["loc"]) or "parameters"
            raise ValueError(f"sim: {name}={first.get('input')!r}: {first['msg']}") from None


class Scenario(Protocol):
    def write(self, path: Path) -> dict: ...
    def preview(self, path: Path) -> None: ...


def write_frames(path: Path, frames: Iterator[tuple[str, Frame]], metadata: dict[str, str]) -> dict:
    """Write (key, frame) pairs to an MCAP recording in order; returns counts per key.

    Encoding and chunk compression run on one writer thread (bounded queue, same order, so the
    same bytes) while the caller's generator ray-casts the next frames.
    """
    import queue
    import threading

    from common.recording import RecordingWriter

    counts: dict[str, int] = {}
    q: queue.Queue = queue.Queue(maxsize=16)
    failed: list[BaseException] = []
    done = object()

    def writer() -> None:
        try:
            with RecordingWriter(path, metadata=metadata) as w:
                while (item := q.get()) is not done:
                    w.write(*item)
        except BaseException as e:  # reported by the producer below
            failed.append(e)
            while q.get() is not done:  # keep draining so the producer never blocks
                pass

    th = threading.Thread(target=writer, name="sim-writer", daemon=True)
    th.start()
    try:
        for key, frame in frames:
            if failed:
                break
            q.put((key, frame))
            counts[key] = counts.get(key, 0) + 1
    finally:
        q.put(done)
        th.join()
    if failed:
        raise failed[0]
    return counts


class ParkScenario:
    """The ``park`` field: the robot drives the track for ``seconds`` ending at the designed final pose."""

    #: the layout (replay.sim.layouts) this scenario drives through
    scene_name = "park"
    #: a pedestrian walks across the track when ``params.walker`` (park only)
    has_walker = True

    def scene_options(self) -> dict:
        return {"track_vegetation": self.params.track_vegetation}

    def __init__(self, params: SimParams):
        from replay.sim.layouts import build_scene
        from replay.sim.lidar import T_ROBOT_LIDAR, XT32
        from replay.sim.materials import check_spectra_available
        from replay.sim.motion import Trajectory

        self.params = p = params
        self.model = XT32(columns=p.columns, rate_hz=p.lidar_rate_hz)
        self.T_robot_lidar = T_ROBOT_LIDAR
        check_spectra_available()
        t0 = time.perf_counter()
        self.scene = build_scene(self.scene_name, p.seed, **self.scene_options())
        self.drive = self._drive_profile() if p.physics else None
        self.trajectory = Trajectory(self.scene.path, self.scene.terrain, p.speed_m_s, p.seconds, profile=self.drive)
        if p.walker and self.has_walker:
            self._add_walker()
        self.n_scans = int(np.floor(p.seconds * p.lidar_rate_hz + 1e-9))
        if self.n_scans < 1:
            raise ValueError(f"sim: {p.seconds} s at {p.lidar_rate_hz} Hz is less than one LiDAR sweep")
        self.camera_profile = self._camera_profile() if p.camera else None
        self.render_camera = None
        if self.camera_profile is not None:
            from replay.sim.camera import render_camera_frames

            self.render_camera = render_camera_frames
        log.info("sim scene=%s seed=%d objects=%d build_s=%.2f scans=%d camera=%s", self.scene_name, p.seed, len(self.scene.objects),
                 time.perf_counter() - t0, self.n_scans, self.render_camera is not None)

    def _drive_profile(self):
        from common.frames import RobotProfile
        from replay.sim.physics import DriveProfile, DriveSettings, true_densities

        p, rp = self.params, RobotProfile()
        st = DriveSettings(mass_kg=rp.mass_kg, length_m=rp.length_m, width_m=rp.width_m, densities=true_densities(p.seed))
        if p.disturbances:
            st.slips, st.stop = ((0.3, 0.4, 0.55), (0.65, 0.3, 1.4)), (0.5, 1.5)
        return DriveProfile(self.scene, self.scene.path, p.speed_m_s, p.seconds, st, p.seed)

    def cmd_vel(self, k: int, t_s: float) -> Twist:
        """The commanded velocity at sweep ``k`` (time ``t_s``): forward speed and the path's yaw rate."""
        p, tr = self.params, self.trajectory
        v = float(self.drive.cmd_at(t_s)) if self.drive is not None else p.speed_m_s
        s = float(tr.s_at(t_s))
        ds = 0.05
        h = self.scene.path.heading(np.array([max(s - ds, 0.0), min(s + ds, self.scene.path.length)]))
        w = float(h[1] - h[0]) / (2 * ds) * v
        return Twist(robot=p.robot, seq=k, stamp_ns=self.stamp_ns(k), frame_id="base_link",
                     linear_m_s=np.array([v, 0.0, 0.0]), angular_rad_s=np.array([0.0, 0.0, w]))

    def _add_walker(self) -> None:
        """A pedestrian who walks across the track ahead of the robot: it starts 4 m to one side of
        the point the robot reaches at 75 % of the run, sets off at 15 % of it at 1.2 m/s, crosses in
        front of the robot and stops 4 m on the other side — so the map must let go of where it was."""
        from replay.sim.park import pedestrian_mesh
        from replay.sim.scene import Walk

        p, tr = self.params, self.trajectory
        s = float(tr.s_at(0.75 * p.seconds))
        c = self.scene.path.xy(np.array([s]))[0]
        h = float(self.scene.path.heading(np.array([s]))[0])
        n = np.array([-np.sin(h), np.cos(h)])
        start, speed = c - 4.0 * n, 1.2
        t0 = 0.15 * p.seconds
        walk = Walk(start, speed * n, t0, t0 + 8.0 / speed)
        rng = np.random.default_rng([p.seed, 303])
        mesh = pedestrian_mesh(self.scene.terrain, start, h, whole=True)
        self.scene.add_mover("walker", "Pedestrian", "cloth_red", mesh, walk, rng)

    def _camera_profile(self):
        from common.camera import load_profile

        prof = load_profile(self.params.camera_profile)
        if self.params.camera_hfov_deg is not None:
            K = np.asarray(prof.K, np.float64).copy()
            w = prof.grid_shape[1]
            f = (w / 2.0) / np.tan(np.radians(self.params.camera_hfov_deg) / 2.0)
            K[0, 0], K[1, 1] = f, f * K[1, 1] / K[0, 0]
            prof = prof.updated(K=K)
        return prof

    # --- what gets written ---------------------------------------------------------------------

    def T_world_lidar(self, t_s) -> np.ndarray:
        """True LiDAR poses (N, 4, 4) at times ``t_s`` (s since the start)."""
        return self.trajectory.T_world_robot(t_s) @ self.T_robot_lidar

    def stamp_ns(self, k: int) -> int:
        return self.params.start_ns + int(round(k * 1e9 / self.params.lidar_rate_hz))

    def description(self) -> dict:
        p = self.params
        d = self.scene.describe()
        d["layout"]["final_pose"]["T_world_lidar"] = np.round(self.final_T_world_lidar(), 6).tolist()
        d["sensors"] = {"lidar": {**self.model.describe(), "T_robot_lidar": self.T_robot_lidar.tolist(), "topic": "lidar_scan"}}
        if p.imu_rate_hz > 0:
            from replay.sim.imu import GyroErrors

            d["sensors"]["imu"] = {"rate_hz": p.imu_rate_hz, "frame": "imu_link = base_link (the body)",
                                   "topic": "ext_imu", "orient_sigma_deg": 0.1, "accel_sigma_m_s2": 0.05,
                                   "gyro": {**GyroErrors(np.random.default_rng([p.seed, 405])).describe(),
                                            "sigma_rad_s": 0.005}}
        if self.camera_profile is not None:
            d["sensors"]["camera"] = {"profile": self.camera_profile.model_dump(mode="json"),
                                      "rate_hz": p.lidar_rate_hz / p.camera_every, "topics": ["camera_raw", "camera_rgb"],
                                      "pose": "rendered from the LiDAR pose at the sweep start"}
        d["run"] = {"scenario": p.scenario, "seed": p.seed, "seconds": p.seconds, "speed_m_s": p.speed_m_s,
                    "scans": self.n_scans, "start_ns": p.start_ns, "robot": p.robot,
                    "track_s_m": [self.trajectory.s_start, self.scene.path.length],
                    "truth_grid": {"resolution_m": p.truth_resolution_m, "robot_height_m": p.robot_height_m,
                                   "ground_band_m": 0.15}}
        d["class_table"] = {c.name: c.density_kg_m2 for c in PAPER_CLASSES}
        if self.drive is not None:
            d["physics"] = self.drive.describe()
        return d

    def truth_grid_frame(self) -> Grid:
        from replay.sim.truth import truth_grid

        p = self.params
        g = truth_grid(self.scene, p.truth_resolution_m, p.robot_height_m)
        T0 = self.T_world_lidar(np.zeros(1))[0]
        return Grid(robot=p.robot, seq=0, stamp_ns=p.start_ns, frame_id="world", origin_xy=g.origin_xy,
                    resolution_m=g.resolution_m, layers=g.layers(),
                    robot_xy_yaw=np.array([T0[0, 3], T0[1, 3], yaw_of(T0)]))

    def frames(self, progress: Callable[[int], None] | None = None) -> Iterator[tuple[str, Frame]]:
        """(key, frame) pairs in stamp order (see the module docstring)."""
        from replay.sim.imu import GyroErrors, imu_samples
        from replay.sim.lidar import simulate_sweep
        from replay.sim.truth import point_labels

        p, keys, m = self.params, Keys(self.params.robot), self.model
        yield keys.topic("truth_scene"), SceneDescription(robot=p.robot, seq=0, stamp_ns=p.start_ns, frame_id="world",
                                                          json_text=json.dumps(self.description(), sort_keys=True))
        yield keys.topic("truth_grid"), self.truth_grid_frame()
        col_t = m.column_times_s()
        self._imu_seq = -1
        gyro = GyroErrors(np.random.default_rng([p.seed, 405]))  # one gyro per run: its bias drifts on
        for k in range(self.n_scans):
            t0 = k / p.lidar_rate_hz
            stamp = self.stamp_ns(k)
            T_cols = self.T_world_lidar(t0 + col_t)
            sweep = simulate_sweep(self.scene, m, T_cols, np.random.default_rng([p.seed, 101, k]), t0 + col_t)
            if p.imu_rate_hz > 0:  # the samples of the period up to this sweep's start, before it (stamp order:
                # a robot's IMU speaks long before its first sweep, and the odometry levels on the latest one)
                t_imu = t0 - np.arange(0.0, 1.0 / p.lidar_rate_hz - 1e-9, 1.0 / p.imu_rate_hz)[::-1]
                for j, (q, w, f) in enumerate(imu_samples(self.trajectory.T_world_robot, t_imu,
                                                          np.random.default_rng([p.seed, 404, k]), gyro=gyro)):
                    self._imu_seq += 1
                    yield keys.topic("ext_imu"), ImuSample(
                        robot=p.robot, seq=self._imu_seq, stamp_ns=p.start_ns + int(round(t_imu[j] * 1e9)),
                        frame_id="robot", orientation_xyzw=q, gyro_rad_s=w, accel_m_s2=f, imu_frame="imu_link")
            yield keys.topic("cmd_vel"), self.cmd_vel(k, t0)
            yield keys.topic("truth_pose"), Pose(robot=p.robot, seq=k, stamp_ns=stamp, frame_id="world",
                                                 T_world_lidar=T_cols[0])
            yield keys.topic("lidar_scan"), LidarScan(robot=p.robot, seq=k, stamp_ns=stamp, frame_id="lidar",
                                                      points=sweep.points, intensity=sweep.intensity,
                                                      point_time_s=sweep.point_time_s, ring=sweep.ring, sensor="lidar")
            yield keys.topic("truth_labels"), PointLabels(robot=p.robot, seq=k, stamp_ns=stamp, frame_id="lidar",
                                                          labels=point_labels(self.scene, sweep.object_id),
                                                          class_names=list(CLASS_NAMES), scan_seq=k)
            if self.render_camera is not None and k % p.camera_every == 0:
                for name, frame in self.render_camera(self.scene, T_cols[0], self.camera_profile,
                                                      np.random.default_rng([p.seed, 202, k]), p.robot, k, stamp, t_s=t0):
                    yield keys.topic(name), frame
            if progress is not None:
                progress(k)

    def metadata(self) -> dict[str, str]:
        p = self.params
        return {"generator": "tta sim", "scenario": p.scenario, "seed": str(p.seed), "seconds": repr(p.seconds),
                "speed_m_s": repr(p.speed_m_s), "physics": str(p.physics),
                "track_vegetation": str(p.track_vegetation), "disturbances": str(p.disturbances), "lidar_rate_hz": repr(p.lidar_rate_hz), "lidar_columns": str(p.columns),
                "camera_rate_hz": repr(p.lidar_rate_hz / p.camera_every),
                "scans": str(self.n_scans), "camera": str(self.render_camera is not None), "robot": p.robot}

    def write(self, path: Path, progress: Callable[[int], None] | None = None) -> dict:
        return write_frames(Path(path), self.frames(progress), self.metadata())

    def preview(self, path: Path) -> None:
        from replay.sim.preview import draw_preview

        t = np.linspace(0.0, self.params.seconds, max(int(self.params.seconds * 5), 2))
        draw_preview(self.scene, self.T_world_lidar(t)[:, :2, 3], Path(path))

    def final_T_world_lidar(self) -> np.ndarray:
        """True LiDAR pose at the end of the recording (the layout's final pose), 4×4."""
        return self.T_world_lidar(np.array([self.params.seconds]))[0]


class SafetyScenario(ParkScenario):
    """The ``safety`` field (replay/sim/safety.py): a straight drive (``tta demo``: 10 s) towards solid
    things with plant-like spectra — a green-painted post, a green tarpaulin on a frame, persons in green
    and in khaki — beside tall grass and bushes; their truth is ¬Plants. Written as the park (same keys,
    drive physics), without the walking pedestrian; ``track_vegetation`` is not offered."""

    scene_name = "safety"
    has_walker = False

    def scene_options(self) -> dict:
        if self.params.track_vegetation:
            raise ValueError("sim: track_vegetation is a park option; the safety scenario has none")
        return {}


#: scenario name -> factory(params) -> Scenario
SCENARIOS: dict[str, Callable[[SimParams], Scenario]] = {
    "park": ParkScenario,
    "safety": SafetyScenario,
}

# --- other scenarios register here ---------------------------------------------------------------
# (imported here, after SCENARIOS, because calibration.py builds on this module's Scenario types)
from replay.sim.calibration import CalibrationScenario  # noqa: E402

SCENARIOS["calibration"] = CalibrationScenario


def make_scenario(params: SimParams) -> Scenario:
    """The scenario object for ``params`` (unknown names are a ValueError listing the known ones)."""
    factory = SCENARIOS.get(params.scenario)
    if factory is None:
        raise ValueError(f"sim: unknown scenario {params.scenario!r}; known: {', '.join(sorted(SCENARIOS))}")
    return factory(params)
