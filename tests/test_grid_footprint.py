"""Footprint clearing: the cells the robot's footprint covered are known traversed ground, those ahead
and those the map has evidence for are left alone (services/grid_publisher/footprint.py)."""
from __future__ import annotations

import numpy as np

from common.geometry import make_T, rot_z
from services.grid_publisher.footprint import FootprintTrail
from services.grid_publisher.layers import empty_layers


def test_the_trail_of_the_footprint_is_known_ground_and_nothing_else_changes():
    res = 0.1
    trail = FootprintTrail(res, length_m=1.2, width_m=0.8)
    # 3 m along +x at 0.05 m of ground height, poses 0.5 m apart (a grid publisher that missed poses)
    for x in np.arange(0.0, 3.01, 0.5):
        trail.add(make_T(None, [x, 0.0, 0.05]))
    layers = empty_layers(100, 100, 250.0)  # 10 × 10 m from (-5, -5): row = y, column = x
    origin = np.array([-5.0, -5.0])
    layers["known"][50, 60] = 1.0  # the map saw something 1 m ahead of the start, on the track
    layers["density_kg_m2"][50, 60] = 40.0
    n = trail.apply(origin, layers)
    X, Y = np.meshgrid(origin[0] + (np.arange(100) + 0.5) * res, origin[1] + (np.arange(100) + 0.5) * res)
    inside = (X > -0.55) & (X < 3.55) & (np.abs(Y) < 0.35)
    outside = (X < -0.65) | (X > 3.65) | (np.abs(Y) > 0.45)
    seen = np.zeros_like(inside)
    seen[50, 60] = True
    assert inside[50, 60] and layers["known"][inside].all() and (layers["density_kg_m2"][inside & ~seen] == 0).all()
    assert layers["density_kg_m2"][50, 60] == 40.0  # evidence stays
    assert not layers["known"][outside].any() and (layers["density_kg_m2"][outside] == 250.0).all()
    np.testing.assert_allclose(layers["ground_z"][inside & ~seen], 0.05, atol=1e-6)
    assert n == int((layers["known"] > 0).sum()) - 1
    # turned 90°: the rectangle turns with the yaw (0.8 m along x, 1.2 m along y)
    t2 = FootprintTrail(res, 1.2, 0.8)
    t2.add(make_T(rot_z(np.pi / 2), [0.0, 0.0, 0.0]))
    l2 = empty_layers(100, 100, 250.0)
    t2.apply(origin, l2)
    assert l2["known"][(np.abs(X) < 0.35) & (np.abs(Y) < 0.55)].all() and not l2["known"][np.abs(X) > 0.45].any()
    m = len(t2)
    assert t2.prune(np.array([50.0, 0.0]), 10.0) == m and len(t2) == 0
