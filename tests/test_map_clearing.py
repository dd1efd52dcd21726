"""Free-space clearing: beams that pass through a voxel take it out of the map (a person who walked
away), porous vegetation that keeps returning some beams stays (services/map_keeper/clearing.py)."""
from __future__ import annotations

import numpy as np

from common.config import PAPER_CLASSES
from common.frames import DensityCloud
from common.voxel_index import pack_ijk
from services.map_keeper.clearing import ClearingSettings, RangeImage
from services.map_keeper.keeper import KeeperSettings, MapKeeper

C = len(PAPER_CLASSES)


def _wall(x: float = 10.0, floor_m: float = 1.05) -> np.ndarray:
    """Beams of an XT-32-like sensor at the origin (rings 1° apart, 0.18° azimuth steps, ±20° round
    +x) ending on a vertical wall at x, or on the floor ``floor_m`` below the sensor first, metres."""
    az, el = np.meshgrid(np.radians(np.arange(-20.0, 20.0, 0.18)), np.radians(np.arange(-16.0, 15.5, 1.0)))
    d = np.column_stack([(np.cos(el) * np.cos(az)).ravel(), (np.cos(el) * np.sin(az)).ravel(), np.sin(el).ravel()])
    t_wall = x / d[:, 0]
    t_floor = np.where(d[:, 2] < 0, -floor_m / np.minimum(d[:, 2], -1e-9), np.inf)
    return d * np.minimum(t_wall, t_floor)[:, None]


def _cloud(points: np.ndarray, seq: int, x_sensor: float = 0.0) -> DensityCloud:
    """A cloud of ``points`` (LiDAR frame) from a sensor at world (x_sensor, 0, 0)."""
    n = len(points)
    T = np.eye(4)
    T[0, 3] = x_sensor
    cp = np.zeros((n, C), np.float32)
    cp[:, 4] = 1.0  # Pedestrian
    return DensityCloud(robot="r1", seq=seq, stamp_ns=seq * 100_000_000, frame_id="lidar",
                        points=points.astype(np.float32), density_kg_m2=np.full(n, 2400.0, np.float32),
                        class_prob=cp, class_names=[c.name for c in PAPER_CLASSES], index=np.zeros(n, np.float32),
                        in_fov=np.ones(n, bool), T_world_lidar=T)


def _keys(points: np.ndarray) -> np.ndarray:
    return np.unique(pack_ijk(np.floor(points / 0.1).astype(np.int64)))


def test_a_voxel_a_beam_went_through_is_seen_through_and_one_at_its_return_or_between_rings_is_not():
    # the sensor 5 cm above the world's z = 0, so the centres of voxels k = 0 lie on its horizontal
    # ring: 5 m in front of the wall: seen through; at the wall (its own return): kept; behind it:
    # kept; beyond the sensor's ±20°: no evidence. At 12 m the horizontal ring's neighbours pass
    # 21 cm above and below: the voxels k = ±1 there (10 cm off the ring) are between rings: no beam
    # went through them, no evidence.
    T = np.eye(4)
    T[2, 3] = 0.05
    img = RangeImage(_wall(15.0), ClearingSettings())
    keys = pack_ijk(np.array([[50, 0, 0], [149, 0, 0], [150, 0, 0], [170, 0, 0], [0, 50, 0], [120, 0, 1], [120, 0, -1],
                              [120, 0, 0]]))
    got = img.seen_through(keys, 0.1, T)
    assert got.tolist() == [True, False, False, False, False, False, False, True]


def test_a_person_who_walked_away_is_cleared_and_the_keeper_reports_it_as_evicted():
    """The sensor drives at 1.5 m/s towards a wall 14 m ahead; a person stands 7 m ahead for 0.6 s,
    then is gone: the beams that now reach the floor and wall behind that spot clear it."""
    k = MapKeeper(KeeperSettings(), list(PAPER_CLASSES))
    rng = np.random.default_rng(0)
    body = np.column_stack([rng.uniform(6.9, 7.1, 400), rng.uniform(-0.2, 0.2, 400), rng.uniform(-0.95, 0.6, 400)])
    for s in range(6):
        xs = 0.15 * s
        k.ingest(_cloud(np.vstack([body - [xs, 0, 0], _wall(14.0 - xs)]), s, xs))
    k.take_changes()
    # the voxel right on the floor (k = −10, the floor is k = −11) is kept like a thick ground layer
    # (VoxelMap.GROUND_KEEP); everything above it must go
    person = _keys(body[body[:, 2] >= -0.9])
    assert len(k.map.lookup(person)) == len(person)
    gone_at = None
    for s in range(6, 36):
        xs = 0.15 * s
        k.ingest(_cloud(_wall(14.0 - xs), s, xs))
        if gone_at is None and len(k.map.lookup(person)) == 0:
            gone_at = s
    assert gone_at is not None and gone_at - 6 <= 20, (gone_at, len(k.map.lookup(person)), len(person))  # 2 s at 10 Hz
    _, evicted = k.take_changes()
    assert np.isin(person, evicted).all() and k.counters.cleared >= len(person)
    floor = k.map.lookup(_keys(np.column_stack([np.linspace(5, 9, 50), np.zeros(50), np.full(50, -1.05)])))
    assert len(floor) >= 30  # the floor under where the person stood stays (the bottom of its columns)


def test_porous_vegetation_that_keeps_returning_some_beams_keeps_its_voxels():
    k = MapKeeper(KeeperSettings(), list(PAPER_CLASSES))
    rng = np.random.default_rng(2)
    bush = np.column_stack([rng.uniform(4.0, 4.4, 300), rng.uniform(-0.3, 0.3, 300), rng.uniform(-0.95, 0.2, 300)])
    keys = _keys(bush)
    for s in range(60):  # every other scan sees the bush, the others pass through it to the wall
        k.ingest(_cloud(np.vstack([bush, _wall()]) if s % 2 == 0 else _wall(), s))
    assert len(k.map.lookup(keys)) == len(keys)


def test_clearing_off_keeps_everything():
    k = MapKeeper(KeeperSettings(clearing=False), list(PAPER_CLASSES))
    body = np.column_stack([np.full(50, 5.02), np.zeros(50), np.linspace(-0.95, 0.5, 50)])
    k.ingest(_cloud(np.vstack([body, _wall()]), 0))
    for s in range(1, 30):
        k.ingest(_cloud(_wall(), s))
    assert len(k.map.lookup(_keys(body))) == len(_keys(body)) and k.counters.cleared == 0
