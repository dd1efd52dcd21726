"""The camera_calibration service as a real process: CameraRaw in, SpectralCube out, bad frames
rejected and counted (status queryable)."""
from __future__ import annotations

import numpy as np
import zenoh
from conftest import status_of, wait_for, wait_service

from common.camera import default_profile
from common.codec import decode, encode
from common.frames import CameraRaw, SpectralCube
from common.geometry import make_T
from replay.sim.calibration import MeshScene, quad_grid
from replay.sim.camera import render_camera_frames


def small_profile(raw_w: int = 192, raw_h: int = 144):
    p = default_profile()
    h, w = raw_h // 3, raw_w // 3
    s = w / p.grid_shape[1]
    K = [[p.K[0][0] * s, 0.0, (w - 1) / 2], [0.0, p.K[1][1] * s, (h - 1) / 2], [0.0, 0.0, 1.0]]
    return p.updated(raw_width=raw_w, raw_height=raw_h, K=K)


def grey_wall_scene(level: float = 0.4) -> MeshScene:
    s = MeshScene()
    o = s.add_object("wall", "Building", "grey", level)
    v, t = quad_grid(np.array([-20.0, 20.0]), np.array([-20.0, 20.0]))
    v = np.stack([np.full(len(v), 4.0), v[:, 0], v[:, 1]], 1)  # vertical wall 4 m ahead of the LiDAR
    s.add_mesh(v, t, np.full(len(t), o))
    return s


def test_service_turns_raw_frames_into_cubes_and_rejects_bad_ones(spawn, session, tmp_path):
    prof = small_profile()
    path = prof.to_toml(tmp_path / "cam.toml")
    proc = spawn("run", "camera_calibration", "--opt", f"profile={path}")
    wait_service(session, "camera_calibration")
    cubes: list[bytes] = []
    session.declare_subscriber("tta/r1/camera/cube", zenoh.handlers.Callback(
        lambda s: cubes.append(s.payload.to_bytes()), indirect=False))
    pub = session.declare_publisher("tta/r1/camera/raw", congestion_control=zenoh.CongestionControl.BLOCK)
    scene, rng = grey_wall_scene(0.4), np.random.default_rng(1)
    T = make_T(None, (0.0, 0.0, 1.0))
    good = [render_camera_frames(scene, T, prof, rng, "r1", k, k * 100_000_000, with_rgb=False)[0][1] for k in range(3)]
    bad_size = CameraRaw(robot="r1", seq=10, stamp_ns=1, frame_id="camera", mosaic=np.full((144, 189), 100, np.uint16),
                         exposure_s=0.004, gain=1.0, bit_depth=12)
    bad_depth = good[0].model_copy(update={"seq": 11, "bit_depth": 10, "mosaic": good[0].mosaic >> 2})
    zero = good[0].model_copy(update={"seq": 12, "mosaic": np.zeros_like(good[0].mosaic)})
    sat = good[0].model_copy(update={"seq": 13, "mosaic": np.full_like(good[0].mosaic, 4095)})
    other = good[0].model_copy(update={"seq": 14, "camera": "other_cam"})
    def handled() -> int:
        st = status_of(session, "camera_calibration") or {}
        return st.get("processed", 0) + st.get("rejected", 0)

    # the raw input is latest-only: send one frame at a time so none is skipped
    last = good[2].model_copy(update={"seq": 20})  # raw frames 2..19 never came (or were skipped)
    for n, payload in enumerate([encode(f) for f in (good[0], bad_size, bad_depth, zero, sat, other, good[1])]
                                + [b"\x93 not a frame", encode(last)]):
        pub.put(payload)
        assert wait_for(lambda n=n: handled() == n + 1, 10), proc.log()
    assert wait_for(lambda: len(cubes) == 3, 15), f"{len(cubes)} cubes\n{proc.log()}"
    st = wait_for(lambda: (s := status_of(session, "camera_calibration")) and s["rejected"] == 6 and s, 5)
    assert st, status_of(session, "camera_calibration")
    assert st["published"] == 3 and st["errors"] == 0, st
    assert st["extra"]["rejected_by_reason"] == {"format": 2, "all_zero": 1, "saturated": 1, "camera": 1}, st
    cube = decode(cubes[-1], SpectralCube)
    h, w = prof.grid_shape
    assert cube.reflectance.shape == (h, w, 8) and cube.valid.shape == (h, w) and cube.raw_seq == 20
    assert [decode(c, SpectralCube).seq for c in cubes] == [0, 1, 2]  # cubes count on: no false gaps downstream
    np.testing.assert_allclose(cube.wavelengths_nm, prof.centres_nm())
    np.testing.assert_allclose(cube.K, prof.K_array())
    np.testing.assert_allclose(cube.T_cam_lidar, prof.T_array())
    assert cube.valid.mean() > 0.9
    inner = cube.reflectance[5:-5, 5:-5][cube.valid[5:-5, 5:-5]]
    assert abs(float(np.median(inner)) - 0.4) < 0.01, np.median(inner, axis=0)  # grey: nominal M is exact
    log = proc.log()
    assert "Traceback" not in log and log.count("rejected service=camera_calibration") == 6, log
    assert "expects 144" in log and "all zero" in log and "saturated" in log and "10-bit" in log
