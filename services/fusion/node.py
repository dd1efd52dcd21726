"""``tta run fusion``: odom/scan + camera/cube (+ camera/rgb) → fusion/cloud (docs/design.md §1.2–1.4).

Each deskewed scan is paired with the buffered cube nearest in time; its points are projected with
the cube's K / T_cam_lidar, z-buffered and bilinearly sampled; the metric, p(c|s) and the expected
mass density (Eq. 4) go out as one DensityCloud with every point of the scan (``in_fov`` False and
the prior density where there is no spectrum). Which cube and when is decided by
:class:`services.fusion.pairing.Pairing` (a pure object, unit-tested without processes): a scan that
arrives before a cube of its time is held up to ``hold_ms`` of sensor time (the newest stamp received),
so a replay at ``--rate max`` pairs as a robot does live; a scan with no cube within ``tolerance_ms`` is counted (``no_cube``) and still
published, all points flagged. A scan after the newest cube is fused at once when the camera's next
cube cannot be closer (the scan is within half the camera's recent period of the newest cube and
within tolerance): a 10 Hz camera with a 20 Hz LiDAR would otherwise hold every other scan for one
camera period. Until the camera's first cube (or first frame of any kind) arrives, scans are held
up to ``first_cube_wait_ms`` instead (at most ``startup_pending`` of them): at a cold start the
camera's path comes up later than the odometry's, and with ``hold_ms`` alone the first 0.8 s of
scans went out without spectra (8 of the 10 scans of a cold 1 s demo). If that wait runs out, the
camera counts as lost and ``hold_ms`` applies from then on (``startup_wait_expired``).
Bad cubes (missing calibration, all zero, saturated) are rejected with a counted FrameError, never
a crash.

Options (``--opt key=value`` or ``[services.fusion]``): declared once, with defaults, units and
meanings, in services/fusion/options.py (``tta run fusion --help``, docs/configuration.md).

Of the CPU per scan, about a third is decoding the scan and cube frames (common.codec) and a little
less than half the fusion itself (projection, z-buffer, sampling of the points in the camera's
view); ``check_cube`` decides "dark frame" on the 1/16 sub-sample it already takes for saturation
and scans the full cube only when that finds nothing positive (same verdicts, less CPU). Figures:
docs/benchmarks.md §7.
"""
from __future__ import annotations

import collections

import numpy as np

from common.codec import FrameError
from common.config import TtaConfig
from common.frames import DensityCloud, DeskewedScan, RgbImage, SpectralCube
from common.geometry import transform_points
from common.service import Input, Output, Service
from services.fusion.classes import GaussianClassModel
from services.fusion.indices import RGB_METRICS
from services.fusion.options import Options
from services.fusion.otsu import StableThreshold
from services.fusion.pairing import Pairing
from services.fusion.projection import nearest_sample, project_to_image, spectra_on_points
from services.fusion.safe import SafetyModel
from services.fusion.segmentation import DEFAULT_MODEL, DEFAULT_SAFETY_MODEL, Segmenter, warm_up

CUBE = SpectralCube.schema_id


def check_cube(cube: SpectralCube, saturated_fraction: float = 0.5) -> None:
    """Raise FrameError for a cube fusion cannot use (named field and reason)."""
    K = cube.K
    if not (K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] == 1 and K[2, 0] == 0 and K[2, 1] == 0):
        raise FrameError(CUBE, "K", "missing or invalid intrinsics (fx, fy > 0 and last row 0 0 1 needed): calibrate the camera")
    # T_cam_lidar: a rigid transform, checked once when the cube was decoded (common.frames.Transform)
    h, w, b = cube.reflectance.shape
    if h < 2 or w < 2 or b < 2:
        raise FrameError(CUBE, "reflectance", f"cube {h}×{w}×{b} is too small (≥ 2×2 pixels and ≥ 2 bands)")
    if np.any(np.diff(cube.wavelengths_nm) <= 0):
        raise FrameError(CUBE, "wavelengths_nm", "band centres must increase")
    if not cube.valid.any():
        raise FrameError(CUBE, "valid", "no valid pixel (dark or saturated frame)")
    refl = cube.reflectance
    with np.errstate(invalid="ignore"):
        # saturation on every 4th pixel of every 4th row: a frame-level decision, no full-size copy
        sub, vsub = refl[::4, ::4], cube.valid[::4, ::4]
        # NaN compares False: an all-NaN cube is dark too; the full cube is only scanned when the
        # sub-sample has no positive value (a normal frame decides on 1/16 of it)
        if not np.any(sub > 0) and not np.any(refl > 0):
            raise FrameError(CUBE, "reflectance", "all-zero (or non-finite) reflectance: dark frame")
        sat = float(np.mean(sub[vsub] >= 1.5)) if vsub.any() else 0.0
    if sat > saturated_fraction:
        raise FrameError(CUBE, "reflectance", f"{sat:.0%} of valid pixels saturated (reflectance ≥ 1.5)")


class Fusion(Service):
    name = "fusion"
    options_model = Options
    tick_hz = 50.0

    def __init__(self, cfg: TtaConfig, options: dict | None = None):
        super().__init__(cfg, options)
        o = self.options
        self.inputs = {
            "scan": Input("odom_scan", DeskewedScan, mode="fifo", depth=o.scan_depth),
            "cube": Input("camera_cube", SpectralCube, mode="fifo", depth=o.cube_depth),
            "rgb": Input("camera_rgb", RgbImage, mode="latest"),
        }
        self.outputs = {"cloud": Output("fusion_cloud", block=True)}
        self.tolerance_ns = int(o.tolerance_ms * 1e6)
        # the camera's path is faster than the odometry's, so cubes wait here for their scans: a
        # buffer of the last 8 cubes (0.8 s) lost the cubes of every scan the odometry delivered
        # > 0.8 s late, 11–83 of the demo's 100 scans on a slow host. Now up to cube_buffer cubes are
        # held, but no more than cube_keep of those older than the newest fused scan − tolerance.
        # Before the camera's first frame: the longer wait of a cold start (module docstring).
        self.pairing = Pairing(tolerance_ns=self.tolerance_ns, hold_ns=int(o.hold_ms * 1e6), cube_cap=o.cube_buffer,
                               cube_keep=o.cube_keep, max_pending=o.max_pending, first_wait_s=o.first_cube_wait_ms / 1e3,
                               startup_pending=max(o.max_pending, o.startup_pending))
        self.rgb: RgbImage | None = None
        self.prior = o.prior_density_kg_m2
        self.cell_px = o.zbuffer_cell_px
        self.tol_m = o.zbuffer_tol_m
        self.tol_rel = o.zbuffer_tol_rel
        self.sat_frac = o.saturated_fraction
        self.out_frame = o.frame
        method = o.method
        model_path = o.model
        model = GaussianClassModel.load(model_path or DEFAULT_MODEL) if (method == "model" or model_path
                                                                          or DEFAULT_MODEL.is_file()) else None
        safety = SafetyModel.load(o.safety_model or DEFAULT_SAFETY_MODEL) if method == "safe" else None
        self.seg = Segmenter(cfg.classes, metric=o.metric, method=method, model=model, safety=safety, width=o.index_width,
                             blue_nm=o.blue_nm, threshold=StableThreshold(o.threshold_alpha, initial=o.initial_threshold))
        self.class_names = [c.name for c in cfg.classes]
        self.seq = 0
        self.stats = collections.Counter()

    # --- inputs -------------------------------------------------------------------------------
    def setup(self) -> None:
        self.warm_in_background(warm_up)  # the class and safety models' kernels (segmentation.warm_up)

    def on_frame(self, input_name: str, frame) -> None:
        if input_name == "cube":
            self.pairing.camera_seen()  # a frame it cannot use says the camera is up too
            check_cube(frame, self.sat_frac)
            self.pairing.add_cube(frame)
            self._flush(force=False)
        elif input_name == "rgb":
            self.rgb = frame
        else:
            self.pairing.add_scan(frame, self._origin_ns)
            self._flush(force=False)

    def on_tick(self) -> None:
        self._flush(force=False)

    def close(self) -> None:
        if self.pairing.pending:  # publishers are gone at shutdown: say what was not fused
            self.log.warning("unfused_at_shutdown service=fusion scans=%d", len(self.pairing.pending))

    def _flush(self, force: bool) -> None:
        """Fuse the scans the pairing says are ready (services/fusion/pairing.py)."""
        p = self.pairing
        held = len(p.pending)
        for scan, cube, origin_ns in p.ready(force):
            if p.camera_lost_now:
                p.camera_lost_now = False
                self.log.warning("no_camera_yet service=fusion waited_s=%.1f scans_held=%d (fused without "
                                 "spectra until a cube arrives)", p.first_wait_s, held)
            self._fuse(scan, cube, origin_ns)

    # --- the work -----------------------------------------------------------------------------
    def _rgb_for(self, pts: np.ndarray, idx: np.ndarray) -> np.ndarray | None:
        """RGB (M, 3) 0..1 of the points ``idx`` from the latest RGB frame, None when it does not cover all."""
        if self.rgb is None or self.seg.metric not in RGB_METRICS | {"evi"} or idx.size == 0:
            return None
        img = self.rgb.image
        uv, _, inside = project_to_image(pts[idx], self.rgb.K, self.rgb.T_cam_lidar, img.shape[1], img.shape[0],
                                         self.rgb.distortion)
        if not inside.all():
            self.stats["rgb_partial"] += 1
            return None
        return nearest_sample(img, uv).astype(np.float32) / 255.0

    def _fuse(self, scan: DeskewedScan, cube: SpectralCube | None, origin_ns: int = 0) -> None:
        """Fuse and publish one scan with its cube (None: none in tolerance); the cloud carries the
        scan's end-to-end origin time."""
        try:
            cloud = self.build_cloud(scan, cube)
        except Exception as e:  # never lose the scan: publish it with no spectrum (prior density)
            self.stats["fusion_errors"] += 1
            self.log.error("fusion_failed service=fusion scan_seq=%d error=%r (published without spectra)", scan.seq, e)
            cloud = self.build_cloud(scan, None)
        self.publish("cloud", cloud, origin_ns=origin_ns or None)

    def build_cloud(self, scan: DeskewedScan, cube: SpectralCube | None) -> DensityCloud:
        """The DensityCloud of one scan with its paired cube (None: no cube in tolerance)."""
        pts = scan.points
        n = pts.shape[0]
        C = len(self.class_names)
        prob = np.zeros((n, C), np.float32)
        index = np.full(n, np.nan, np.float32)
        in_fov = np.zeros(n, bool)
        metric = self.seg.metric
        if cube is None:
            self.stats["no_cube"] += 1
            if self.stats["no_cube"] == 1 or self.stats["no_cube"] % 100 == 0:
                self.log.warning("no_cube service=fusion scan_seq=%d stamp_ns=%d cubes=%d tolerance_ms=%.0f total=%d",
                                 scan.seq, scan.stamp_ns, len(self.pairing.cubes), self.tolerance_ns / 1e6,
                                 self.stats["no_cube"])
        else:
            idx, spec, counts = spectra_on_points(pts, cube.reflectance, cube.valid, cube.K, cube.T_cam_lidar,
                                                  cube.distortion, self.cell_px, self.tol_m, self.tol_rel)
            self.stats["points_inside"] += counts["inside"]
            self.stats["points_occluded"] += counts["occluded"]
            self.stats["points_invalid_pixel"] += counts["invalid_pixel"]
            if idx.size:
                res = self.seg.run(spec, cube.wavelengths_nm, self._rgb_for(pts, idx))
                good = idx[res.ok]
                index[idx] = res.index
                prob[good] = res.class_prob[res.ok]
                in_fov[good] = True
                metric = metric if res.method == "index" else f"{metric}+{res.method}"
            self.stats["fused"] += 1
        density = self.seg.densities(prob, in_fov, self.prior)
        self.stats["points"] += n
        self.stats["points_in_fov"] += int(in_fov.sum())
        T = scan.T_world_lidar
        out_pts = pts if self.out_frame == "lidar" else transform_points(T, pts).astype(np.float32)
        cloud = DensityCloud(robot=self.cfg.robot, seq=self.seq, stamp_ns=scan.stamp_ns, frame_id=self.out_frame,
                             points=out_pts, density_kg_m2=density, class_prob=prob, class_names=self.class_names,
                             index=index, in_fov=in_fov, T_world_lidar=T, metric=metric,
                             scan_seq=scan.scan_seq if scan.scan_seq >= 0 else scan.seq)
        self.seq += 1
        return cloud

    def status_extra(self) -> dict:
        t = self.seg.threshold.value
        return {**dict(self.stats), **dict(self.pairing.stats), "pending": len(self.pairing.pending),
                "cubes_buffered": len(self.pairing.cubes),
                "threshold": None if not np.isfinite(t) else round(float(t), 4), "metric": self.seg.metric,
                "method": self.seg.method, "model_fallbacks": self.seg.fallbacks}


def make_service(cfg: TtaConfig, options: dict | None = None) -> Fusion:
    return Fusion(cfg, options)
