"""tta frames -> Foxglove messages (deploy/foxglove/convert.py, translate.py), pure: each message is
encoded by foxglove-sdk and decoded with Foxglove's own protobuf classes (foxglove-schemas-protobuf),
then checked against the frame it came from. ``pipeline_frames`` also makes the recordings of the
view and export tests."""
from __future__ import annotations

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Grid_pb2 import Grid as PbGrid
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from scipy.spatial.transform import Rotation

from common.config import CLASS_NAMES
from common.frames import DensityCloud, Grid, PathCandidates, PathScores, Pose, RgbImage, SpectralCube
from common.geometry import inv_T, make_T, rot_rpy, rot_z
from deploy.foxglove import convert
from deploy.foxglove.translate import Translator, parse_mount

#: the order a scan's outputs are recorded in (the view and export tests' recordings)
ORDER = ("odom_pose", "camera_rgb", "camera_cube", "fusion_cloud", "paths_candidates", "grid", "paths_scores")
T_CAM_LIDAR = make_T(rot_rpy(-np.pi / 2, 0.0, -np.pi / 2), (0.0, -0.1, -0.05))  # camera looks along LiDAR +x


def pipeline_frames(i: int, robot: str = "r1", n_points: int = 500, seed: int = 0) -> dict:
    """One scan's worth of pipeline outputs (topic name -> frame), at stamp i·0.1 s, robot driving along +x."""
    rng = np.random.default_rng(seed + i)
    stamp = 1_000_000_000 + i * 100_000_000
    T = make_T(rot_z(0.05 * i), (0.5 * i, 0.2, 1.2))
    C = len(CLASS_NAMES)
    prob = rng.dirichlet(np.ones(C), n_points).astype(np.float32)
    pts = rng.uniform(-10, 10, (n_points, 3)).astype(np.float32)
    cloud = DensityCloud(robot=robot, seq=i, stamp_ns=stamp, frame_id="lidar", points=pts,
                         density_kg_m2=rng.uniform(0, 50, n_points).astype(np.float32), class_prob=prob,
                         class_names=list(CLASS_NAMES), index=rng.uniform(-1, 1, n_points).astype(np.float32),
                         in_fov=rng.random(n_points) < 0.5, T_world_lidar=T)
    rows, cols = 20, 30
    grid = Grid(robot=robot, seq=i, stamp_ns=stamp, frame_id="world", origin_xy=np.array([0.5 * i - 1.5, -1.0]),
                resolution_m=0.1, robot_xy_yaw=np.array([0.5 * i, 0.2, 0.05 * i]),
                layers={"density_kg_m2": rng.uniform(0, 100, (rows, cols)).astype(np.float32),
                        "known": (rng.random((rows, cols)) < 0.8).astype(np.float32),
                        "p_plants": rng.random((rows, cols)).astype(np.float32)})
    K = np.array([[200.0, 0, 40], [0, 200.0, 30], [0, 0, 1]])
    rgb = RgbImage(robot=robot, seq=i, stamp_ns=stamp, frame_id="camera", image=rng.integers(0, 255, (60, 80, 3), dtype=np.uint8),
                   K=K, distortion=np.zeros(5), T_cam_lidar=T_CAM_LIDAR)
    wl = np.array([475, 550, 620, 670, 720, 760, 800, 850, 900], np.float32)
    cube = SpectralCube(robot=robot, seq=i, stamp_ns=stamp, frame_id="camera",
                        reflectance=rng.uniform(0, 0.6, (30, 40, 9)).astype(np.float32), wavelengths_nm=wl,
                        fwhm_nm=np.full(9, 20, np.float32), valid=rng.random((30, 40)) < 0.9, K=K / 2,
                        distortion=np.zeros(5), T_cam_lidar=T_CAM_LIDAR)
    pose = Pose(robot=robot, seq=i, stamp_ns=stamp, frame_id="world", T_world_lidar=T)
    K_paths, P = 5, 12
    paths = np.zeros((K_paths, P, 3))
    for k in range(K_paths):
        yaw = (k - 2) * 0.2
        s = np.linspace(0, 4, P)
        paths[k, :, 0] = 0.5 * i + s * np.cos(yaw)
        paths[k, :, 1] = 0.2 + s * np.sin(yaw)
        paths[k, :, 2] = yaw
    cands = PathCandidates(robot=robot, seq=i, stamp_ns=stamp, frame_id="world", paths=paths)
    alpha = np.array([0.1, 0.5, 0.95, 0.7, 0.3])
    scores = PathScores(robot=robot, seq=i, stamp_ns=stamp, frame_id="world", alpha=alpha,
                        swept_mass_kg=-np.log(alpha) * 250, length_m=np.full(K_paths, 4.0), chosen=2, candidates_seq=i)
    return {"odom_pose": pose, "camera_rgb": rgb, "camera_cube": cube, "fusion_cloud": cloud, "grid": grid,
            "paths_candidates": cands, "paths_scores": scores}


def unpack(data: bytes, fields, stride: int, count: int) -> dict[str, np.ndarray]:
    """Fields of a packed Foxglove buffer by their declared offsets and types."""
    np_type = {PackedElementField.FLOAT32: "<f4", PackedElementField.UINT8: "u1"}
    out = {}
    raw = np.frombuffer(data, np.uint8).reshape(count, stride)
    for f in fields:
        t = np.dtype(np_type[f.type])
        out[f.name] = raw[:, f.offset: f.offset + t.itemsize].copy().view(t).ravel()
    return out


def test_cloud_packs_position_density_p_plants_and_class_at_the_declared_offsets():
    cloud = pipeline_frames(3)["fusion_cloud"]
    m = PointCloud.FromString(convert.cloud_to_pointcloud(cloud).encode())
    assert m.frame_id == "lidar" and (m.timestamp.seconds, m.timestamp.nanos) == (1, 300_000_000)
    assert [f.name for f in m.fields] == ["x", "y", "z", "density", "p_plants", "class"]
    n = len(cloud.points)
    assert len(m.data) == n * m.point_stride
    got = unpack(m.data, m.fields, m.point_stride, n)
    np.testing.assert_array_equal(np.stack([got["x"], got["y"], got["z"]], 1), cloud.points)
    np.testing.assert_array_equal(got["density"], cloud.density_kg_m2)
    plants = [i for i, c in enumerate(CLASS_NAMES) if c in ("Grass", "Vegetation")]
    np.testing.assert_allclose(got["p_plants"], cloud.class_prob[:, plants].sum(1), rtol=1e-6)
    np.testing.assert_array_equal(got["class"], cloud.class_prob.argmax(1))


def test_grid_carries_every_layer_as_a_field_in_row_major_cells_at_the_grid_origin():
    grid = pipeline_frames(2)["grid"]
    m = PbGrid.FromString(convert.grid_to_foxglove(grid).encode())
    rows, cols = grid.shape
    assert m.frame_id == "world" and m.column_count == cols
    assert (m.cell_size.x, m.cell_size.y) == (0.1, 0.1)
    assert (m.pose.position.x, m.pose.position.y) == tuple(grid.origin_xy)
    assert [f.name for f in m.fields] == list(grid.layers)
    assert m.row_stride == cols * m.cell_stride and len(m.data) == rows * m.row_stride
    got = unpack(m.data, m.fields, m.cell_stride, rows * cols)
    for name, layer in grid.layers.items():
        np.testing.assert_array_equal(got[name].reshape(rows, cols), layer)  # row = y, col = x in both


def test_rgb_image_is_rgb8_with_its_bytes_and_camera_frame():
    rgb = pipeline_frames(0)["camera_rgb"]
    m = RawImage.FromString(convert.rgb_to_rawimage(rgb.image, rgb.stamp_ns, rgb.camera).encode())
    assert (m.width, m.height, m.encoding, m.step, m.frame_id) == (80, 60, "rgb8", 240, "camera_rgb")
    np.testing.assert_array_equal(np.frombuffer(m.data, np.uint8).reshape(60, 80, 3), rgb.image)


def test_false_colour_puts_nir_red_green_in_rgb_and_blacks_out_invalid_pixels():
    cube = pipeline_frames(0)["camera_cube"]
    assert convert.false_colour_bands(cube.wavelengths_nm) == [6, 3, 1]  # 800, 670, 550 nm
    refl = cube.reflectance.copy()
    refl[:, :20, 6] = 0.5  # left half bright in NIR: vegetation-like, shows red
    refl[:, :20, 3] = 0.05
    refl[:, 20:, 6] = 0.05
    cube = cube.model_copy(update={"reflectance": refl})
    img = convert.false_colour(cube)
    assert img.shape == (30, 40, 3) and img.dtype == np.uint8
    v = cube.valid
    assert img[:, :20, 0][v[:, :20]].mean() > 200 and img[:, 20:, 0][v[:, 20:]].mean() < 40
    assert (img[~v] == 0).all()
    m = RawImage.FromString(convert.cube_to_rawimage(cube).encode())
    assert (m.width, m.height, m.encoding, m.frame_id) == (40, 30, "rgb8", "camera_cms")
    np.testing.assert_array_equal(np.frombuffer(m.data, np.uint8).reshape(30, 40, 3), img)


def _T_of(t) -> np.ndarray:
    return make_T(Rotation.from_quat([t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w]).as_matrix(),
                  (t.translation.x, t.translation.y, t.translation.z))


def test_transforms_chain_world_base_lidar_camera_composes_back_to_the_poses():
    f = pipeline_frames(4)
    T_world_lidar = f["odom_pose"].T_world_lidar
    T_base_lidar = parse_mount("0.3,0,0.9,0,5,90")
    m = FrameTransforms.FromString(convert.transforms(7, T_world_lidar, T_base_lidar, {"cms": T_CAM_LIDAR}).encode())
    chain = {(t.parent_frame_id, t.child_frame_id): _T_of(t) for t in m.transforms}
    assert list(chain) == [("world", "base"), ("base", "lidar"), ("lidar", "camera_cms")]
    assert all(t.timestamp.nanos == 7 for t in m.transforms)
    np.testing.assert_allclose(chain["base", "lidar"], T_base_lidar, atol=1e-9)
    np.testing.assert_allclose(chain["world", "base"] @ chain["base", "lidar"], T_world_lidar, atol=1e-9)
    # a point in the camera frame lands where T_world_lidar · T_lidar_cam puts it
    T_world_cam = chain["world", "base"] @ chain["base", "lidar"] @ chain["lidar", "camera_cms"]
    np.testing.assert_allclose(T_world_cam, T_world_lidar @ inv_T(T_CAM_LIDAR), atol=1e-9)


def test_paths_are_coloured_by_alpha_with_the_chosen_one_highlighted_and_alpha_as_text():
    f = pipeline_frames(1)
    scores, cands = f["paths_scores"], f["paths_candidates"]
    m = SceneUpdate.FromString(convert.paths_to_scene(scores, cands, z=0.4).encode())
    assert len(m.deletions) == 1 and m.deletions[0].type == m.deletions[0].ALL
    assert [e.id for e in m.entities] == [f"path/{k}" for k in range(5)]
    for k, e in enumerate(m.entities):
        main = e.lines[-1]
        assert e.frame_id == "world" and len(main.points) == 12
        np.testing.assert_allclose([(p.x, p.y) for p in main.points], cands.paths[k, :, :2])
        assert all(p.z == pytest.approx(0.4) for p in main.points)
        assert f"alpha={scores.alpha[k]:.2f}" in e.texts[0].text
    greens = [e.lines[-1].color.g - e.lines[-1].color.r for e in m.entities]
    assert np.argsort(greens).tolist() == np.argsort(scores.alpha).tolist()  # greener = higher alpha
    chosen = m.entities[scores.chosen]
    others = [e for k, e in enumerate(m.entities) if k != scores.chosen]
    assert len(chosen.lines) == 2 and all(len(e.lines) == 1 for e in others)  # outline + line
    assert chosen.lines[-1].thickness > max(e.lines[-1].thickness for e in others)
    assert chosen.texts[0].text.startswith("chosen") and not any(e.texts[0].text.startswith("chosen") for e in others)
    # paths carried by the scores themselves win; no paths at all gives only the deletion
    own = scores.model_copy(update={"paths": cands.paths[:, :6] + 1.0})
    m2 = SceneUpdate.FromString(convert.paths_to_scene(own, cands).encode())
    assert m2.entities[0].lines[-1].points[0].x == pytest.approx(cands.paths[0, 0, 0] + 1.0)
    assert len(m2.entities[0].lines[-1].points) == 6
    assert len(SceneUpdate.FromString(convert.paths_to_scene(scores, None).encode()).entities) == 0


def test_translator_sends_camera_transforms_with_each_pose_and_skips_channels_without_sinks():
    f = pipeline_frames(5)
    tr = Translator(parse_mount("0,0,1.0"))
    out = tr.handle("camera_cube", f["camera_cube"])
    assert [t for t, _ in out] == ["/camera/cube", "/tf"]  # first sight of the camera: its transform
    assert [t for t, _ in tr.handle("camera_cube", f["camera_cube"])] == ["/camera/cube"]  # unchanged: not again
    (topic, tf), = tr.handle("odom_pose", f["odom_pose"])
    pairs = [(t.parent_frame_id, t.child_frame_id) for t in FrameTransforms.FromString(tf.encode()).transforms]
    assert pairs == [("world", "base"), ("base", "lidar"), ("lidar", "camera_cms")]
    assert tr.base_z == pytest.approx(0.2)  # LiDAR at 1.2 m, mounted 1.0 m above the base
    (topic, scene), = tr.handle("paths_scores", f["paths_scores"])  # before any candidates: nothing to draw
    assert topic == "/paths" and len(SceneUpdate.FromString(scene.encode()).entities) == 0
    (topic, scene), = tr.handle("paths_candidates", f["paths_candidates"])  # ... drawn when they come
    assert len(SceneUpdate.FromString(scene.encode()).entities) == 5
    assert tr.handle("paths_candidates", f["paths_candidates"]) == []  # nothing pending any more
    (topic, scene), = tr.handle("paths_scores", f["paths_scores"])
    assert len(SceneUpdate.FromString(scene.encode()).entities) == 5
    only_grid = lambda t: t == "/grid"  # noqa: E731
    assert tr.handle("fusion_cloud", f["fusion_cloud"], only_grid) == []
    assert [t for t, _ in tr.handle("grid", f["grid"], only_grid)] == ["/grid"]
    assert not tr.wanted("fusion_cloud", only_grid) and tr.wanted("paths_candidates", only_grid)
    with pytest.raises(ValueError):
        parse_mount("1,2")


def test_shipped_layout_shows_cloud_grid_paths_images_and_counters_on_channels_the_view_has():
    import json
    from pathlib import Path

    from deploy.foxglove.translate import CHANNELS
    from services.grid_publisher.layers import LAYERS

    layout = json.loads((Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json").read_text())
    panels = layout["configById"]

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)  # every panel placed, none missing
    three_d = next(c for k, c in panels.items() if k.startswith("3D!"))
    assert set(three_d["topics"]) == {"/fusion/cloud", "/grid", "/paths"} <= set(CHANNELS)
    assert three_d["topics"]["/fusion/cloud"]["colorField"] in convert.CLOUD_DTYPE.names
    assert three_d["topics"]["/grid"]["colorField"] in LAYERS
    assert three_d["followTf"] in (convert.WORLD, convert.BASE, convert.LIDAR)
    images = {c["imageMode"]["imageTopic"] for k, c in panels.items() if k.startswith("Image!")}
    assert images == {"/camera/rgb", "/camera/cube"}
    assert {c["topicPath"] for k, c in panels.items() if k.startswith("RawMessages!")} == {"/status"}
