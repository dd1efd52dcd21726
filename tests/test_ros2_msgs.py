"""common.ros2_msgs cores without Zenoh: type hashes, key layouts, attachment bytes, driver layouts."""
from __future__ import annotations

import numpy as np
import pytest
import zenoh

from common import ros2_keys as K
from common import ros2_msgs as R
from common.frames import Grid


def test_rihs01_hashes_match_the_published_ones():
    # published in ROS 2 (rosidl generated type_hash / rmw_zenoh design.md examples)
    assert R.type_hash("std_msgs/msg/String") == "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    assert R.type_hash(R.POINTCLOUD2) == "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5"
    # as `ros2 topic info -v` prints them for robot_state_publisher's /tf_static and a map subscriber
    assert R.type_hash(R.TF_MESSAGE) == "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"
    assert R.type_hash(R.OCCUPANCY_GRID) == "RIHS01_8d348150c12913a31ee0ec170fbf25089e4745d17035792a1ba94d6f0bc0cfc7"
    h = R.type_hash(R.GRID_MAP)
    assert h.startswith("RIHS01_") and len(h) == 71 and h != R.type_hash("grid_map_msgs/msg/GridMapInfo")


def test_key_layouts_of_both_styles():
    assert K.bridge_key("/ns/points") == "ns/points"
    assert K.bridge_key("/points", "/bot1") == "bot1/points"
    assert K.rmw_key("/chatter", "std_msgs/msg/String", 0) == (
        "0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18")
    tok = K.rmw_entity_token("MP", 0, "8b20917502ee955ac4476e0266340d5c", 0, 10, "talker", "/chatter", "std_msgs/msg/String",
                             qos="::,7:,:,:,,")
    # the publisher token rmw_zenoh's design.md shows for the demo talker
    assert tok == ("@ros2_lv/0/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
                   "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,")
    assert K.rmw_node_token(0, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "listener") == \
        "@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"


def test_attachment_is_zenoh_ext_serialisation_of_seq_timestamp_gid():
    from zenoh.ext import Int64, z_deserialize, z_serialize

    gid = bytes(range(16))
    b = K.pack_attachment(5, 1_700_000_000_123, gid)
    assert len(b) == 33
    assert b == z_serialize((Int64(5), Int64(1_700_000_000_123), gid)).to_bytes()
    seq, ts, g = z_deserialize(tuple[Int64, Int64, bytes], zenoh.ZBytes(b))
    assert (int(seq), int(ts), g) == (5, 1_700_000_000_123, gid)
    assert K.unpack_attachment(b) == (5, 1_700_000_000_123, gid)
    with pytest.raises(R.RosInputError):
        K.unpack_attachment(b[:20])


def _hesai_cloud(n=500, organised_rows=0, row_pad=0):
    """The Hesai ROS 2 driver's layout: x y z intensity f4, ring u2, timestamp f8 (absolute s)."""
    rng = np.random.default_rng(1)
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "timestamp"],
                   "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f8"], "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 32})
    a = np.zeros(n, dt)
    a["x"], a["y"], a["z"] = rng.uniform(-30, 30, (3, n)).astype(np.float32)
    a["intensity"] = rng.uniform(0, 255, n)
    a["ring"] = np.arange(n) % 32
    a["timestamp"] = 1_700_000_000.5 + np.linspace(0, 0.1, n)
    a["x"][:10] = a["y"][:10] = a["z"][:10] = 0  # no return
    a["x"][10:12] = np.nan
    h = organised_rows or 1
    m = R._cloud(a, "hesai_lidar", 1_700_000_000_000_000_000,
                 [("x", 7), ("y", 7), ("z", 7), ("intensity", 7), ("ring", 4), ("timestamp", 8)], height=h)
    if row_pad:
        w = n // h
        rows = np.frombuffer(a.tobytes(), np.uint8).reshape(h, w * 32)
        m.data = np.concatenate([rows, np.zeros((h, row_pad), np.uint8)], axis=1).reshape(-1)
        m.row_step = w * 32 + row_pad
    return a, m


@pytest.mark.parametrize("rows,pad", [(0, 0), (10, 0), (10, 12)])
def test_hesai_cloud_to_scan_any_layout(rows, pad):
    a, m = _hesai_cloud(500, rows, pad)
    m = R.deserialize(R.serialize(m, R.POINTCLOUD2), R.POINTCLOUD2)
    scan, removed = R.pointcloud2_to_scan(m, "r1", 3)
    keep = np.ones(500, bool)
    keep[:12] = False
    assert removed == 12 and len(scan.points) == 488
    assert np.array_equal(scan.points[:, 0], a["x"][keep]) and np.array_equal(scan.ring, a["ring"][keep])
    t0 = a["timestamp"][keep].min()
    assert scan.stamp_ns == round(t0 * 1e9)
    assert np.allclose(scan.point_time_s, a["timestamp"][keep] - t0, atol=1e-6)


def test_malformed_clouds_are_named():
    _, m = _hesai_cloud()
    m.data = m.data[:100]
    with pytest.raises(R.RosInputError, match="truncated"):
        R.pointcloud2_to_scan(m, "r1", 0)
    _, m = _hesai_cloud()
    m.fields = m.fields[:4]
    with pytest.raises(R.RosInputError) as e:
        R.pointcloud2_to_scan(m, "r1", 0)
    assert e.value.reason == "missing_field"
    with pytest.raises(R.RosInputError) as e:
        R.deserialize(b"\x00\x01\x00\x00garbage", R.POINTCLOUD2)
    assert e.value.reason == "cdr"


def test_cost_is_monotone_with_unknown_minus_one():
    d = np.linspace(0, 5000, 2001, dtype=np.float32)
    c = R.cost_from_density(d)
    assert c[0] == 0 and c[-1] == 100 and (np.diff(c.astype(int)) >= 0).all()
    assert R.cost_from_density(np.array([R.COST_LETHAL_KG_M2], np.float32))[0] == 100
    assert R.cost_from_density(np.array([np.nan, 5.0], np.float32), np.array([1.0, 0.0]))[:].tolist() == [-1, -1]


def test_gridmap_index_order_puts_the_plus_x_plus_y_cell_first():
    layer = np.zeros((4, 6), np.float32)
    layer[3, 5] = 7.0  # our last cell: the +x, +y corner
    layer[0, 1] = 3.0  # x index 1, y index 0
    g = Grid(robot="r1", seq=0, stamp_ns=0, frame_id="world", origin_xy=np.array([1.0, 2.0]), resolution_m=0.5,
             layers={"density_kg_m2": layer}, robot_xy_yaw=np.zeros(3))
    m = R.deserialize(R.serialize(R.grid_to_gridmap(g), R.GRID_MAP), R.GRID_MAP)
    arr = m.data[0]
    assert arr.layout.dim[0].label == "column_index" and arr.layout.dim[0].size == 4
    assert arr.layout.dim[1].label == "row_index" and arr.layout.dim[1].size == 6
    assert arr.data[0] == 7.0  # grid_map index (0, 0)
    # grid_map index (i, j): x = centre_x + length_x/2 - (i + 0.5) * res; column-major data[j * 6 + i]
    i, j = 6 - 1 - 1, 4 - 1 - 0
    assert arr.data[j * 6 + i] == 3.0
    assert (m.info.pose.position.x, m.info.pose.position.y) == (1.0 + 1.5, 2.0 + 1.0)
    assert (m.info.length_x, m.info.length_y) == (3.0, 2.0)


def test_tf_tree_chains_static_transforms():
    t = R.TfTree()
    T1 = np.eye(4)
    T1[:3, 3] = (1, 0, 0)
    T2 = np.eye(4)
    T2[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T2[:3, 3] = (0, 0, 0.5)
    t.add("base_link", "lidar", T1)
    t.add("base_link", "cam", T2)
    T_cam_lidar = t.lookup("cam", "lidar")
    assert np.allclose(T_cam_lidar, np.linalg.inv(T2) @ T1)
    assert t.lookup("cam", "nowhere") is None


def test_fuzzed_cdr_is_converted_or_rejected_by_name():
    """Random byte flips, truncations and header edits of real messages: every one converts to a
    valid frame or raises RosInputError (the bridge's 'rejected, counted per reason'), nothing else."""
    from test_ros2_bridge import scan_cloud

    rng = np.random.default_rng(11)
    cloud = bytearray(R.serialize(R.scan_to_pointcloud2(scan_cloud(50), "l"), R.POINTCLOUD2))
    img = bytearray(R.serialize(R.msg(R.IMAGE, header=R.header(1, "c"), height=4, width=5, encoding="rgb8", is_bigendian=0,
                                      step=15, data=np.arange(60, dtype=np.uint8)), R.IMAGE))
    reasons = {}
    for base, typename in ((cloud, R.POINTCLOUD2), (img, R.IMAGE)):
        for _ in range(400):
            b = bytearray(base)
            kind = rng.integers(3)
            if kind == 0:
                for i in rng.integers(0, min(120, len(b)), rng.integers(1, 4)):  # the header, fields, sizes
                    b[i] = rng.integers(256)
            elif kind == 1:
                b = b[: rng.integers(0, len(b))]
            else:
                i = rng.integers(0, len(b))
                b[i] ^= 1 << rng.integers(8)
            try:
                m = R.decode_ros(bytes(b), typename)
                if typename == R.POINTCLOUD2:
                    R.pointcloud2_to_scan(m, "r1", 0)
                else:
                    R.image_pixels(m)
                reasons["ok"] = reasons.get("ok", 0) + 1
            except R.RosInputError as e:
                reasons[e.reason] = reasons.get(e.reason, 0) + 1
    assert reasons.get("cdr", 0) > 0 and len(reasons) > 3, reasons


@pytest.mark.parametrize("rows,cols,with_known,with_density", [(4, 6, True, True), (7, 3, False, True), (5, 5, True, False),
                                                               (1, 1, True, True)])
def test_gridmap_cdr_is_byte_equal_to_rosbags_serialiser(rows, cols, with_known, with_density):
    rng = np.random.default_rng(rows * cols)
    layers = {"max_height": rng.random((rows, cols)).astype(np.float32),
              "p_plants": np.where(rng.random((rows, cols)) > 0.5, np.nan, 0.3).astype(np.float32)}
    if with_density:
        layers["density_kg_m2"] = rng.uniform(0, 3000, (rows, cols)).astype(np.float32)
    if with_known:
        layers["known"] = (rng.random((rows, cols)) > 0.3).astype(np.float32)
    g = Grid(robot="r1", seq=0, stamp_ns=12_345_678_901, frame_id="world", origin_xy=np.array([-3.25, 7.5]),
             resolution_m=0.1, layers=layers, robot_xy_yaw=np.zeros(3))
    ref = bytes(R.serialize(R.grid_to_gridmap(g, "odom"), R.GRID_MAP))
    assert bytes(R.gridmap_cdr(g, "odom")) == ref


def test_pointcloud2_from_cdr_equals_rosbags_and_does_not_copy():
    _, m = _hesai_cloud(300, 10, 12)
    cdr = R.serialize(m, R.POINTCLOUD2)
    a, b = R.deserialize(cdr, R.POINTCLOUD2), R.pointcloud2_from_cdr(cdr)
    for k in ("height", "width", "is_bigendian", "point_step", "row_step", "is_dense"):
        assert getattr(a, k) == getattr(b, k), k
    assert a.header == b.header and a.fields == b.fields and np.array_equal(a.data, b.data)
    assert np.shares_memory(b.data, np.frombuffer(cdr, np.uint8))
    for cut in (3, 20, 60, len(cdr) - 1):
        with pytest.raises(R.RosInputError):
            R.pointcloud2_from_cdr(cdr[:cut])


def test_imu_fields_flagged_absent_come_out_zero_not_as_the_drivers_placeholders():
    """sensor_msgs/Imu marks a field it does not provide with covariance[0] = −1; drivers often leave
    the identity quaternion there, which would read as "level"."""
    acc = R.msg("geometry_msgs/msg/Vector3", x=0.5, y=0.0, z=9.8)
    rate = R.msg("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.3)
    ident = R.msg("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0)
    absent = np.array([-1.0] + [0.0] * 8)

    def imu(o_cov, g_cov, a_cov):
        m = R.msg(R.IMU, header=R.header(5, "imu_link"), orientation=ident, orientation_covariance=o_cov,
                  angular_velocity=rate, angular_velocity_covariance=g_cov,
                  linear_acceleration=acc, linear_acceleration_covariance=a_cov)
        return R.imu_arrays(R.deserialize(R.serialize(m, R.IMU), R.IMU))

    full = imu(np.zeros(9), np.zeros(9), np.zeros(9))
    assert np.allclose(full["orientation_xyzw"], [0, 0, 0, 1]) and full["gyro_rad_s"][2] == pytest.approx(0.3)
    no_orientation = imu(absent, np.zeros(9), np.zeros(9))
    assert not no_orientation["orientation_xyzw"].any() and no_orientation["accel_m_s2"][2] == pytest.approx(9.8)
    no_gyro = imu(np.zeros(9), absent, np.zeros(9))
    assert not no_gyro["gyro_rad_s"].any() and no_gyro["orientation_xyzw"][3] == 1.0
    assert not imu(np.zeros(9), np.zeros(9), absent)["accel_m_s2"].any()
    with pytest.raises(R.RosInputError, match="provides no"):
        imu(absent, absent, absent)
