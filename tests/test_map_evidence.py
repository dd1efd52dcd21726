"""The map's densities come from spectral evidence (Eq. 4 over the summed class probabilities),
never from the no-spectrum prior; a voxel only points without a spectrum reached is unclassified."""
from __future__ import annotations

import numpy as np

from common.codec import decode, encode
from common.config import PAPER_CLASSES
from common.frames import DensityCloud, MapUpdate
from common.voxel_index import pack_ijk
from services.map_keeper.keeper import KeeperSettings, MapKeeper
from services.map_keeper.voxels import evidence_density

NAMES = [c.name for c in PAPER_CLASSES]
D = np.array([c.density_kg_m2 for c in PAPER_CLASSES])


def _cloud(points, probs, in_fov, seq=0) -> DensityCloud:
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    n = len(pts)
    cp = np.broadcast_to(np.asarray(probs, np.float32), (n, len(NAMES))).copy()
    fov = np.broadcast_to(np.asarray(in_fov, bool), (n,)).copy()
    cp[~fov] = 1.0 / len(NAMES)
    dens = np.where(fov, cp @ D.astype(np.float32), np.float32(2400.0))  # fusion's prior outside the view
    return DensityCloud(robot="r1", seq=seq, stamp_ns=seq * 100_000_000, frame_id="world", points=pts,
                        density_kg_m2=dens.astype(np.float32), class_prob=cp, class_names=NAMES,
                        index=np.zeros(n, np.float32), in_fov=fov, T_world_lidar=np.eye(4))


def _one_hot(name: str) -> np.ndarray:
    p = np.zeros(len(NAMES), np.float32)
    p[NAMES.index(name)] = 1.0
    return p


def test_eq4_on_summed_class_probabilities_and_nan_without_evidence():
    score = np.array([[3.0, 0, 1.0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0], [0, 0, 2.0, 0, 0, 0, 0]])
    d = evidence_density(score, D)
    assert d[0] == np.float32((3 * 20 + 2400) / 4) and np.isnan(d[1]) and d[2] == 2400.0
    surface = np.array([c.surface for c in PAPER_CLASSES])
    up = evidence_density(score, D, ~surface)  # without Track: grass alone, nothing, nothing
    assert up[0] == 20.0 and np.isnan(up[1]) and np.isnan(up[2])


def test_points_without_a_spectrum_never_set_a_voxels_density():
    k = MapKeeper(KeeperSettings(clearing=False), list(PAPER_CLASSES))
    grass, seen_only_by_lidar = (1.05, 1.05, 0.55), (3.05, 1.05, 0.55)
    # the grass voxel: seen twice with a grass spectrum and three times from outside the camera's view
    k.ingest(_cloud([grass] * 4, _one_hot("Grass"), True, seq=0))
    k.ingest(_cloud([grass] * 6 + [seen_only_by_lidar] * 5, _one_hot("Grass"), False, seq=1))
    k.ingest(_cloud([grass] * 4, _one_hot("Grass"), True, seq=2))
    view = k.map.everything()
    at = {tuple(v): i for i, v in enumerate(view.ijk.tolist())}
    g = at[tuple(np.floor(np.array(grass) / 0.1).astype(int))]
    u = at[tuple(np.floor(np.array(seen_only_by_lidar) / 0.1).astype(int))]
    assert view.density_kg_m2[g] == 20.0 and view.spectral_points[g] == 8.0 and view.hits[g] == 14
    assert view.density_max_kg_m2[g] == 2400.0  # the points' own densities still hold the prior
    assert np.isnan(view.density_kg_m2[u]) and view.class_id[u] == 255 and view.spectral_points[u] == 0.0


def test_map_updates_carry_the_evidence_and_nan_for_unclassified_voxels():
    k = MapKeeper(KeeperSettings(clearing=False), list(PAPER_CLASSES))
    k.ingest(_cloud([(0.05, 0.05, 0.55), (0.25, 0.05, 0.55)], np.stack([_one_hot("Obstacle"), _one_hot("Grass")]),
                    [True, False]))
    v = k.map.everything()
    up = MapUpdate(robot="r1", seq=0, stamp_ns=0, frame_id="world", voxel_size_m=0.1, ijk=v.ijk, hits=v.hits,
                   density_kg_m2=v.density_kg_m2, density_raised_kg_m2=v.density_raised_kg_m2,
                   spectral_points=v.spectral_points, density_max_kg_m2=v.density_max_kg_m2,
                   density_mean_kg_m2=v.density_mean_kg_m2, p_plants=v.p_plants, class_id=v.class_id,
                   last_seen_ns=v.last_seen_ns, evicted_ijk=np.zeros((0, 3), np.int32), class_names=NAMES)
    back = decode(encode(up), MapUpdate)
    order = np.argsort(pack_ijk(back.ijk))
    assert back.density_kg_m2[order][0] == 2400.0 and np.isnan(back.density_kg_m2[order][1])
    assert back.as_of_seq == -1 and back.schema_id == "tta.MapUpdate/2"


def test_a_new_density_for_a_class_resends_every_voxel_with_evidence_on_it():
    """Learned d_m (reprice): the voxels with evidence on the changed class go out again at once, priced
    anew, not only when seen again; a voxel without that evidence does not."""
    k = MapKeeper(KeeperSettings(clearing=False), list(PAPER_CLASSES))
    grass, post, lidar_only = (1.05, 1.05, 0.55), (3.05, 1.05, 0.55), (5.05, 1.05, 0.55)
    k.ingest(_cloud([grass] * 4, _one_hot("Grass"), True, seq=0))
    k.ingest(_cloud([post] * 4, _one_hot("Obstacle"), True, seq=1))
    k.ingest(_cloud([lidar_only] * 3, _one_hot("Grass"), False, seq=2))
    k.take_changes()
    assert len(k.take_changes()[0]) == 0  # nothing pending
    d = k.map.class_density_kg_m2.copy()
    assert k.reprice(d) == 0  # the same table: nothing to send
    d[NAMES.index("Grass")] = 45.0
    assert k.reprice(d) == 1
    view, evicted = k.take_changes()
    assert len(evicted) == 0 and view.ijk.tolist() == [list(np.floor(np.array(grass) / 0.1).astype(int))]
    assert view.density_kg_m2[0] == 45.0 and view.density_raised_kg_m2[0] == 45.0
    assert k.map.everything().density_kg_m2.tolist().count(2400.0) == 1  # the post kept its density
