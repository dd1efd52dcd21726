"""Every frame type survives encode → decode unchanged (hypothesis-generated shapes and values),
and decoding rejects what is not a valid frame with one FrameError naming schema and field."""
from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from common import frames as F
from common.codec import FrameError, _zero_copy_body, decode, encode
from common.geometry import make_T, rot_rpy

finite32 = st.floats(-1e4, 1e4, width=32, allow_nan=False, allow_infinity=False)
finite64 = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)


def arr(dtype, shape, elements=None):
    return hnp.arrays(dtype, shape, elements=elements)


@st.composite
def header(draw, frame_id="lidar"):
    return dict(robot=draw(st.sampled_from(["r1", "tractor-7", "mower_2"])), seq=draw(st.integers(0, 2**40)),
                stamp_ns=draw(st.integers(0, 2**62)), frame_id=frame_id)


@st.composite
def transform(draw):
    a = draw(st.tuples(*[st.floats(-3.1, 3.1)] * 3))
    t = draw(st.tuples(*[st.floats(-1e3, 1e3)] * 3))
    return make_T(rot_rpy(*a), t)


@st.composite
def lidar_scan(draw):
    n = draw(st.integers(0, 300))
    return F.LidarScan(**draw(header()), points=draw(arr(np.float32, (n, 3), finite32)),
                       intensity=draw(arr(np.float32, (n,), finite32)), point_time_s=draw(arr(np.float32, (n,), finite32)),
                       ring=draw(arr(np.uint16, (n,))))


@st.composite
def camera_raw(draw):
    h, w, bits = draw(st.integers(1, 30)), draw(st.integers(1, 30)), draw(st.sampled_from([10, 12, 16]))
    return F.CameraRaw(**draw(header("camera")), mosaic=draw(arr(np.uint16, (h, w), st.integers(0, 2**bits - 1))),
                       exposure_s=draw(st.floats(1e-5, 1.0)), gain=draw(st.floats(0.1, 64)), bit_depth=bits)


@st.composite
def spectral_cube(draw):
    h, w, b = draw(st.integers(1, 12)), draw(st.integers(1, 12)), draw(st.integers(1, 9))
    return F.SpectralCube(**draw(header("camera")), reflectance=draw(arr(np.float32, (h, w, b), finite32)),
                          wavelengths_nm=draw(arr(np.float32, (b,), finite32)), fwhm_nm=draw(arr(np.float32, (b,), finite32)),
                          valid=draw(arr(np.bool_, (h, w))), K=draw(arr(np.float64, (3, 3), finite64)),
                          distortion=draw(arr(np.float64, (5,), finite64)), T_cam_lidar=draw(transform()))


@st.composite
def rgb_image(draw):
    h, w = draw(st.integers(1, 16)), draw(st.integers(1, 16))
    return F.RgbImage(**draw(header("camera")), image=draw(arr(np.uint8, (h, w, 3))), K=np.eye(3),
                      distortion=np.zeros(5), T_cam_lidar=draw(transform()))


@st.composite
def pose(draw):
    return F.Pose(**draw(header("world")), T_world_lidar=draw(transform()), degenerate=draw(st.booleans()),
                  condition=draw(finite64))


@st.composite
def deskewed(draw):
    n = draw(st.integers(0, 200))
    return F.DeskewedScan(**draw(header()), points=draw(arr(np.float32, (n, 3), finite32)),
                          intensity=draw(arr(np.float32, (n,), finite32)), T_world_lidar=draw(transform()))


@st.composite
def density_cloud(draw):
    n, c = draw(st.integers(0, 200)), draw(st.integers(1, 7))
    return F.DensityCloud(**draw(header(draw(st.sampled_from(["lidar", "world"])))),
                          points=draw(arr(np.float32, (n, 3), finite32)), density_kg_m2=draw(arr(np.float32, (n,), finite32)),
                          class_prob=draw(arr(np.float32, (n, c), finite32)), class_names=[f"c{i}" for i in range(c)],
                          index=draw(arr(np.float32, (n,))), in_fov=draw(arr(np.bool_, (n,))), T_world_lidar=draw(transform()))


@st.composite
def map_update(draw):
    m, k = draw(st.integers(0, 100)), draw(st.integers(0, 20))
    return F.MapUpdate(**draw(header("world")), voxel_size_m=0.1, ijk=draw(arr(np.int32, (m, 3))),
                       hits=draw(arr(np.uint32, (m,))), density_kg_m2=draw(arr(np.float32, (m,), finite32)),
                       density_raised_kg_m2=draw(arr(np.float32, (m,), finite32)),
                       spectral_points=draw(arr(np.float32, (m,), finite32)),
                       density_max_kg_m2=draw(arr(np.float32, (m,), finite32)),
                       density_mean_kg_m2=draw(arr(np.float32, (m,), finite32)), p_plants=draw(arr(np.float32, (m,), finite32)),
                       class_id=draw(arr(np.uint8, (m,))), last_seen_ns=draw(arr(np.int64, (m,))),
                       evicted_ijk=draw(arr(np.int32, (k, 3))))


@st.composite
def grid(draw):
    r, c = draw(st.integers(0, 20)), draw(st.integers(0, 20))
    names = draw(st.lists(st.sampled_from(["density_kg_m2", "known", "ground_z", "max_height", "p_plants", "class"]),
                          min_size=1, max_size=6, unique=True))
    return F.Grid(**draw(header("world")), origin_xy=draw(arr(np.float64, (2,), finite64)), resolution_m=0.1,
                  layers={n: draw(arr(np.float32, (r, c))) for n in names}, robot_xy_yaw=draw(arr(np.float64, (3,), finite64)))


@st.composite
def candidates(draw):
    k, p, d = draw(st.integers(1, 10)), draw(st.integers(1, 20)), draw(st.sampled_from([2, 3]))
    return F.PathCandidates(**draw(header("world")), paths=draw(arr(np.float64, (k, p, d), finite64)),
                            n_poses=draw(arr(np.int32, (k,), st.integers(1, p))),
                            robot_profile=F.RobotProfile(mass_kg=draw(st.floats(1, 20000))))


@st.composite
def scores(draw):
    k = draw(st.integers(1, 10))
    return F.PathScores(**draw(header("world")), alpha=draw(arr(np.float64, (k,), st.floats(0, 1))),
                        swept_mass_kg=draw(arr(np.float64, (k,), finite64)), length_m=draw(arr(np.float64, (k,), finite64)),
                        chosen=draw(st.integers(-1, k - 1)))


@st.composite
def labels(draw):
    n = draw(st.integers(0, 100))
    return F.PointLabels(**draw(header()), labels=draw(arr(np.uint8, (n,))), class_names=["a", "b"], scan_seq=3)


@st.composite
def status(draw):
    return F.Status(**draw(header("robot")), service="fusion", received=draw(st.integers(0, 10**9)),
                    latency_ms_p95=draw(st.floats(0, 1e3)), extra={"x": 1})


@st.composite
def scene(draw):
    return F.SceneDescription(**draw(header("world")), json_text=draw(st.text(max_size=200)))


@st.composite
def extrinsics(draw):
    k = draw(st.integers(0, 4))
    return F.Extrinsics(**draw(header("robot")), child_frames=[f"sensor_{i}" for i in range(k)],
                        T_robot_child=np.stack([draw(transform()) for _ in range(k)]) if k else np.zeros((0, 4, 4)))


@st.composite
def ext_odometry(draw):
    return F.ExternalOdometry(**draw(header("world")), T_parent_child=draw(transform()),
                              twist=draw(arr(np.float64, (6,), finite64)), pose_covariance=draw(arr(np.float64, (6, 6), finite64)),
                              twist_covariance=draw(arr(np.float64, (6, 6), finite64)))


@st.composite
def imu(draw):
    return F.ImuSample(**draw(header("robot")), orientation_xyzw=draw(arr(np.float64, (4,), finite64)),
                       gyro_rad_s=draw(arr(np.float64, (3,), finite64)), accel_m_s2=draw(arr(np.float64, (3,), finite64)))


@st.composite
def twist(draw):
    return F.Twist(**draw(header("base_link")), linear_m_s=draw(arr(np.float64, (3,), finite64)),
                   angular_rad_s=draw(arr(np.float64, (3,), finite64)))


@st.composite
def density_segment(draw):
    c = draw(st.integers(0, 7))
    return F.DensitySegment(**draw(header("world")), t0_ns=draw(st.integers(0, 2**62)), class_names=[f"c{i}" for i in range(c)],
                            area_m2=draw(arr(np.float64, (c,), finite64)), other_area_m2=draw(st.floats(0, 10)),
                            alpha=draw(st.floats(0, 2)), v_cmd_m_s=draw(st.floats(-3, 3)), v_meas_m_s=draw(st.floats(-3, 3)),
                            length_m=draw(st.floats(0, 5)), used=draw(st.booleans()), reason=draw(st.text(max_size=20)))


@st.composite
def density_estimate(draw):
    c = draw(st.integers(0, 7))
    return F.DensityEstimate(**draw(header("world")), class_names=[f"c{i}" for i in range(c)],
                             density_kg_m2=draw(arr(np.float64, (c,), finite64)), sd_kg_m2=draw(arr(np.float64, (c,), finite64)),
                             table_kg_m2=draw(arr(np.float64, (c,), finite64)), area_m2=draw(arr(np.float64, (c,), finite64)),
                             confident=draw(arr(np.uint8, (c,))), segments_used=draw(st.integers(0, 10**6)),
                             frozen=draw(st.booleans()))


STRATEGIES = {
    F.LidarScan: lidar_scan(), F.CameraRaw: camera_raw(), F.SpectralCube: spectral_cube(), F.RgbImage: rgb_image(),
    F.Pose: pose(), F.DeskewedScan: deskewed(), F.DensityCloud: density_cloud(), F.MapUpdate: map_update(),
    F.Grid: grid(), F.PathCandidates: candidates(), F.PathScores: scores(), F.PointLabels: labels(),
    F.Status: status(), F.SceneDescription: scene(),
    F.Extrinsics: extrinsics(), F.ExternalOdometry: ext_odometry(), F.ImuSample: imu(),
    F.Twist: twist(), F.DensitySegment: density_segment(), F.DensityEstimate: density_estimate(),
}


def test_every_schema_has_a_round_trip_strategy():
    assert set(STRATEGIES) == set(F.SCHEMAS.values())


def assert_same(a, b):
    assert type(a) is type(b)
    for name in type(a).model_fields:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, name
            np.testing.assert_array_equal(x, y, err_msg=name)
        elif isinstance(x, dict) and x and isinstance(next(iter(x.values())), np.ndarray):
            assert x.keys() == y.keys()
            for k in x:
                np.testing.assert_array_equal(x[k], y[k])
        else:
            assert x == y, name


@pytest.mark.parametrize("model", list(STRATEGIES), ids=lambda m: m.schema_id)
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data())
def test_frame_round_trips_through_codec(model, data):
    frame = data.draw(STRATEGIES[model])
    payload = encode(frame)
    back = decode(payload, model, robot=frame.robot)
    assert_same(frame, back)
    assert encode(back) == payload  # re-encoding is byte-identical
    # a valid frame takes the zero-copy path (its fallback would hide a bug there behind a slower path)
    assert _zero_copy_body(payload, (model,)) is not None


@pytest.mark.parametrize("model", list(STRATEGIES), ids=lambda m: m.schema_id)
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data(), dseq=st.integers(0, 10**6), dstamp=st.integers(0, 10**12))
def test_the_header_reads_alone_and_a_restamped_frame_is_the_frame_with_its_seqs_and_stamp_moved(model, data, dseq, dstamp):
    from common.codec import header as frame_header
    from common.codec import restamp

    frame = data.draw(STRATEGIES[model])
    payload = encode(frame)
    h = frame_header(payload)
    assert (h.schema, h.robot, h.seq, h.stamp_ns, h.frame_id) == (frame.schema_id, frame.robot, frame.seq,
                                                                  frame.stamp_ns, frame.frame_id)
    moved = {"seq": frame.seq + dseq, "stamp_ns": frame.stamp_ns + dstamp}
    moved.update({k: getattr(frame, k) + dseq for k in type(frame).model_fields
                  if k.endswith("_seq") and getattr(frame, k) >= 0})
    assert restamp(payload, dseq, dstamp) == encode(frame.model_copy(update=moved))  # byte for byte


def scan(n=10, **kw):
    base = dict(robot="r1", seq=1, stamp_ns=5, frame_id="lidar", points=np.zeros((n, 3), np.float32),
                intensity=np.zeros(n, np.float32), point_time_s=np.zeros(n, np.float32), ring=np.zeros(n, np.uint16))
    base.update(kw)
    return F.LidarScan(**base)


def raw_body(frame) -> dict:
    return msgpack.unpackb(encode(frame), raw=False)


def repack(body) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


def expect(payload, field, text, expected=F.LidarScan, robot=None):
    with pytest.raises(FrameError) as e:
        decode(payload, expected, robot=robot)
    assert e.value.field == field, str(e.value)
    assert text in e.value.reason, str(e.value)
    return e.value


def test_not_msgpack_is_rejected_naming_the_payload():
    expect(b"\xc1\xc1garbage", "<payload>", "not msgpack")
    expect(msgpack.packb([1, 2, 3]), "<payload>", "expected a msgpack map")


def test_wrong_or_unknown_schema_id_is_rejected():
    body = raw_body(scan())
    body["schema"] = "tta.Nope/9"
    expect(repack(body), "schema", "unknown schema id")
    expect(encode(F.Pose(robot="r1", seq=0, stamp_ns=0, frame_id="world", T_world_lidar=np.eye(4))), "schema",
           "expected tta.LidarScan/1, got tta.Pose/1")


def test_wrong_dtype_shape_and_truncated_bytes_are_rejected_with_the_field():
    body = raw_body(scan(10))
    body["points"]["dtype"] = "<f8"
    e = expect(repack(body), "points", "expected float32 (N, 3)")
    assert e.schema == "tta.LidarScan/1"
    for junk in (",", "f4,,", "(", "<f4 garbage"):  # numpy's dtype parser raises SyntaxError for some
        body["points"]["dtype"] = junk
        expect(repack(body), "points", "dtype")
    body = raw_body(scan(10))
    body["points"]["shape"] = [10, 4]
    expect(repack(body), "points", "data bytes for shape (10, 4)")
    body = raw_body(scan(10))
    body["intensity"]["data"] = body["intensity"]["data"][:-3]
    expect(repack(body), "intensity", "37 data bytes")
    body = raw_body(scan(10))
    body["ring"] = {"dtype": "<u2", "shape": [9], "data": b"\0" * 18}
    expect(repack(body), "<frame>", "ring has N=9 but points has N=10")
    body = raw_body(scan(10))
    body["points"] = "not an array"
    expect(repack(body), "points", "got str")


def test_nan_positions_and_foreign_robot_are_rejected():
    body = raw_body(scan(4))
    pts = np.zeros((4, 3), np.float32)
    pts[2, 1] = np.nan
    body["points"]["data"] = pts.tobytes()
    expect(repack(body), "points", "non-finite")
    expect(encode(scan(robot="r2")), "robot", "for robot 'r2'", robot="r1")


def test_decoded_arrays_are_zero_copy_views_of_the_payload():
    payload = encode(scan(1000, points=np.ones((1000, 3), np.float32)))
    frame = decode(payload, F.LidarScan)
    whole = np.frombuffer(payload, np.uint8)
    for name in ("points", "intensity", "point_time_s", "ring"):
        a = getattr(frame, name)
        assert not a.flags.writeable and np.shares_memory(a, whole), name
    layers = {"density_kg_m2": np.ones((50, 40), np.float32), "known": np.zeros((50, 40), np.float32)}
    payload = encode(F.Grid(robot="r1", seq=1, stamp_ns=1, frame_id="world", origin_xy=np.zeros(2),
                            resolution_m=0.1, layers=layers, robot_xy_yaw=np.zeros(3)))
    grid = decode(payload, F.Grid)
    assert all(np.shares_memory(v, np.frombuffer(payload, np.uint8)) for v in grid.layers.values())


def test_frames_decoded_from_a_mutable_buffer_own_their_arrays():
    buf = bytearray(encode(scan(100, points=np.ones((100, 3), np.float32))))
    frame = decode(buf, F.LidarScan)
    buf[:] = bytes(len(buf))
    assert (frame.points == 1).all()


def test_constructing_a_bad_frame_in_code_fails_with_a_readable_message():
    with pytest.raises(ValueError, match=r"expected float32 \(N, 3\), got float64 \(10, 4\)"):
        scan(points=np.zeros((10, 4)))
    with pytest.raises(ValueError, match="rotation"):
        F.Pose(robot="r1", seq=0, stamp_ns=0, frame_id="world", T_world_lidar=np.diag([2.0, 1, 1, 1]))


def test_big_arrays_encode_byte_for_byte_as_msgpack_packb():
    """encode() (msgspec) copies array buffers straight into the payload: the bytes must still be
    exactly msgpack's (any msgpack reader, any language, reads them)."""
    rng = np.random.default_rng(3)
    n = 46_000
    big = scan(n, points=rng.normal(size=(n, 3)).astype(np.float32), intensity=rng.random(n, np.float32),
               point_time_s=np.linspace(0, 0.1, n, dtype=np.float32), ring=rng.integers(0, 32, n).astype(np.uint16))
    layers = {k: rng.random((400, 400), np.float32) for k in ("density_kg_m2", "known", "p_plants")}
    grid = F.Grid(robot="r1", seq=2, stamp_ns=7, frame_id="world", origin_xy=np.array([-20.0, -20.0]),
                  resolution_m=0.1, layers=layers, robot_xy_yaw=np.zeros(3))
    for frame in (big, grid, scan(3)):
        payload = encode(frame)
        assert repack(raw_body(frame)) == payload
        assert_same(decode(payload, type(frame)), frame)


def test_check_rigid_accepts_rotations_and_refuses_what_is_not_one():
    from pydantic_core import PydanticCustomError

    from common.arrays import check_rigid

    c, s = np.cos(0.3), np.sin(0.3)
    T = np.array([[c, -s, 0, 1.0], [s, c, 0, 2.0], [0, 0, 1, 3.0], [0, 0, 0, 1]])
    check_rigid(T)
    check_rigid(np.stack([T, np.eye(4)]))
    for bad, what in ((np.diag([1.0, 1.0, -1.0, 1.0]), "not a rotation"),       # a reflection
                      (np.diag([1.0, 1.001, 1.0, 1.0]), "not a rotation"),      # a scale
                      (T + np.diag([0, 0, 0, 1e-3]), "last row"),
                      (np.where(np.eye(4) == 1, np.nan, 0.0), "last row")):
        with pytest.raises(PydanticCustomError, match=what):
            check_rigid(bad)
    with pytest.raises(PydanticCustomError, match="transform 1: rotation"):
        check_rigid(np.stack([T, np.diag([-1.0, 1.0, 1.0, 1.0])]))
