"""``tta run camera_calibration``: ``camera/raw`` (CameraRaw) -> ``camera/cube`` (SpectralCube).

Profile: ``--opt profile=PATH`` (camera profile TOML), else the config's ``camera_profile``, else
``common.camera.default_profile()``. Options: services/camera_calibration/options.py
(``tta run camera_calibration --help``).

A frame is rejected (counted, one WARNING line) when it is from another camera, its mosaic size
or bit depth differs from the profile, it is all zero, or mostly saturated. Partly saturated or
dark pixels are kept with ``valid = False``.
"""
from __future__ import annotations

import collections

from common.camera import load_profile
from common.codec import FrameError
from common.config import TtaConfig
from common.demosaic import MosaicError
from common.frames import CameraRaw, Frame, SpectralCube
from common.service import Input, Output, Service
from services.camera_calibration.cube import CubePipeline
from services.camera_calibration.kernels import warm_up
from services.camera_calibration.options import Options


class CameraCalibration(Service):
    name = "camera_calibration"
    options_model = Options

    def __init__(self, cfg: TtaConfig, options: dict | None = None):
        super().__init__(cfg, options)
        self.profile_path = self.options.profile
        self.profile = load_profile(self.profile_path)
        self.max_saturated = self.options.max_saturated
        self.inputs = {"raw": Input("camera_raw", CameraRaw, mode="latest")}
        self.outputs = {"cube": Output("camera_cube")}
        import cv2

        cv2.setNumThreads(self.options.cv_threads)
        self.pipe = CubePipeline(self.profile)
        self.reasons: collections.Counter = collections.Counter()
        self.last = {"valid_fraction": 0.0, "saturated_fraction": 0.0}
        self.cubes_out = 0

    def setup(self) -> None:
        self.warm_in_background(warm_up)  # the compiled cube pass
        p = self.profile
        self.log.info("profile camera=%s path=%s bands=%d raw=%dx%d bit_depth=%d grid=%dx%d", p.camera,
                      self.profile_path or "default", p.n_bands, p.raw_width, p.raw_height, p.bit_depth,
                      p.grid_shape[1], p.grid_shape[0])

    def _reject(self, field: str, reason: str, key: str) -> None:
        self.reasons[key] += 1
        raise FrameError(CameraRaw.schema_id, field, reason)

    def on_frame(self, input_name: str, frame: Frame) -> None:
        assert isinstance(frame, CameraRaw)
        p = self.profile
        if frame.camera != p.camera:
            self._reject("camera", f"frame is from camera {frame.camera!r} but the profile is for {p.camera!r} "
                                   "(its bands would not match)", "camera")
        try:
            mosaic = frame.mosaic
            if mosaic.size and not mosaic.any():
                self._reject("mosaic", "mosaic is all zero (sensor not streaming or lens cap on)", "all_zero")
            res = self.pipe.process(mosaic, frame.exposure_s, frame.gain, frame.bit_depth)
        except MosaicError as e:
            self._reject("bit_depth" if "bit" in str(e) else "mosaic", str(e), "format")
        if res.saturated_fraction > self.max_saturated:
            self._reject("mosaic", f"{100 * res.saturated_fraction:.0f}% of superpixels saturated "
                                   f"(limit {100 * self.max_saturated:.0f}%): lower the exposure or gain", "saturated")
        self.last = {"valid_fraction": round(float(res.valid.mean()), 4),
                     "saturated_fraction": round(res.saturated_fraction, 4)}
        # the cube's seq counts cubes (consecutive), raw_seq names the raw frame: the raw input is
        # latest-only, so raw frames replaced while busy would otherwise read as losses (seq gaps)
        # on the fusion's lossless cube input
        self.publish("cube", SpectralCube(
            robot=frame.robot, seq=self.cubes_out, stamp_ns=frame.stamp_ns, frame_id="camera",
            reflectance=res.reflectance, wavelengths_nm=p.centres_nm(), fwhm_nm=p.fwhm_array(), valid=res.valid,
            K=self.pipe.K, distortion=self.pipe.distortion, T_cam_lidar=p.T_array(), camera=p.camera,
            raw_seq=frame.seq))
        self.cubes_out += 1

    def status_extra(self) -> dict:
        return {"profile": str(self.profile_path or "default"), "rejected_by_reason": dict(self.reasons), **self.last}


def make_service(cfg: TtaConfig, options: dict | None = None) -> CameraCalibration:
    return CameraCalibration(cfg, options)
