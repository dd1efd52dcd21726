"""The ``safety`` scene: solid things with plant-like spectra beside tall grass and bushes.

A straight dirt track along +x ends at the robot's final pose at the origin (heading +x), as in the
park. Ahead of that pose, where the path scorer's built-in fan (seven 6 m arcs, curvature +0.3 … −0.3
1/m) goes, by design:

- straight ahead: a tall-grass patch (Grass, 0.8 m, transmissive): the way a planner should take;
- ahead-left: a green-painted post (chromium oxide green, a 1.2 m cylinder, Obstacle) across the
  +0.2 arc, a person in green clothing (MUUFL GreenCloth, Pedestrian) across the +0.1 arc, a bush
  beside them across the +0.3 arc;
- ahead-right: a green tarpaulin on a frame (a 2 m × 1 m vertical sheet on two wooden poles,
  Obstacle) across the −0.1/−0.2 arcs, a person in khaki (Pedestrian) across the −0.3 arc, a bush
  behind the tarpaulin.

Beside the driven track: tall grass and bushes on both sides. The materials and their sources are in
:mod:`replay.sim.materials` (``green_paint``, ``green_tarpaulin``, ``cloth_khaki``: the Kubelka–Munk
model of ``common.pigments``; ``cloth_green``: measured MUUFL cloth). Every solid green thing is
¬Plants (truth density 2400 kg/m²), so an obstacle in ``truth/grid``.

``scene.layout['safety']`` lists them: ``solid_green`` and ``tall_grass`` / ``bushes`` entries with
``name``, ``object_ids`` and ``kind``; ``deploy/bench_safety.py`` measures the grid and the chosen path
over them.
"""
from __future__ import annotations

import numpy as np

from replay.sim.motion import TrackPath, body_rotation
from replay.sim.park import GROUND_CELL_M, TRACK_HALF_WIDTH_M, pedestrian_mesh
from replay.sim.scene import (
    Scene,
    SceneBuilder,
    Terrain,
    box_mesh,
    cylinder_mesh,
    draped_patch_mesh,
    ellipsoid_mesh,
    heightfield,
    submesh,
)

#: length of the straight track (m): 20 s at the default 1.5 m/s fits
TRACK_LENGTH_M = 32.0


def build_safety(seed: int) -> Scene:
    """The seeded safety scene (see the module docstring): the layout is fixed, the seed draws the
    terrain's gentle slope, the meshes' jitter and every object's spectrum."""
    ss = np.random.SeedSequence([int(seed), 0x5AFE])
    r_terrain, r_spectra, r_mesh = (np.random.default_rng(s) for s in ss.spawn(3))
    terrain = Terrain(r_terrain)
    path = TrackPath(np.array([[-TRACK_LENGTH_M, 0.0], [-TRACK_LENGTH_M / 2, 0.0], [0.0, 0.0]]), end_heading=0.0)
    extent = np.array([[-TRACK_LENGTH_M - 8.0, -12.0], [20.0, 12.0]])
    b = SceneBuilder("safety", seed, terrain, extent, r_spectra)

    ground_mesh, cen = heightfield(terrain, extent, GROUND_CELL_M)
    on_track = (np.abs(cen[:, 1]) <= TRACK_HALF_WIDTH_M) & (cen[:, 0] <= 0.5)
    b.add("ground_lawn", "lawn", submesh(ground_mesh, ~on_track), kind="ground")
    b.add("ground_track", "dirt", submesh(ground_mesh, on_track), kind="ground")

    def g(x, y) -> float:
        return float(terrain.z(x, y))

    grass: list[dict] = []
    bushes: list[dict] = []
    solid: list[dict] = []

    def tall_grass(name, c, half, height=0.8):
        oid = b.add(name, "tall_grass", draped_patch_mesh(terrain, c, half, 0.0, height, r_mesh, "rect", 0.2, 0.25),
                    transmission=0.55, scatter_depth_m=0.5)
        grass.append({"name": name, "object_ids": [oid], "kind": "tall_grass"})

    def bush(name, c, rad, material="bush"):
        oid = b.add(name, material, ellipsoid_mesh((*c, g(*c) + 0.8 * rad[2]), rad, 0.0, 8, r_mesh, 0.15),
                    transmission=0.25, scatter_depth_m=0.4)
        bushes.append({"name": name, "object_ids": [oid], "kind": "bush"})

    def person(name, xy, yaw, material):
        legs, body = pedestrian_mesh(terrain, xy, yaw)
        ids = [b.add(f"{name}_trousers", material, legs), b.add(f"{name}_shirt", material, body)]
        solid.append({"name": name, "object_ids": ids, "kind": "person", "material": material})

    # --- ahead of the final pose (what the path scorer's fan reaches) ---------------------------
    tall_grass("tall_grass_ahead", (3.8, 0.0), (2.3, 0.7))
    post = b.add("green_post", "green_paint", cylinder_mesh((3.6, 1.35, g(3.6, 1.35) - 0.1), 0.08, 1.3, 12))
    solid.append({"name": "green_post", "object_ids": [post], "kind": "post", "material": "green_paint"})
    person("person_green", (4.6, 1.1), np.pi / 2, "cloth_green")
    bush("bush_ahead_left", (3.0, 2.7), (0.7, 0.7, 0.6))
    tall_grass("tall_grass_ahead_left", (5.6, 2.4), (1.2, 0.8), 0.9)
    # the tarpaulin: a 2 m × 1 m sheet across the right arcs (long side along y) from 0.2 to 1.2 m on two
    # poles; 0.12 m thick with its battens, so the truth grid's 0.1 m columns cannot fall between its faces
    tx, ty0, ty1 = 4.0, -0.95, -2.95
    tz = max(g(tx, ty0), g(tx, ty1))
    sheet = b.add("green_tarpaulin", "green_tarpaulin",
                  box_mesh((tx, (ty0 + ty1) / 2, tz + 0.7), (0.12, abs(ty1 - ty0), 1.0)))
    poles = [b.add(f"tarpaulin_pole{k}", "wood", cylinder_mesh((tx + 0.09, y, g(tx, y) - 0.1), 0.03, 1.35, 8))
             for k, y in enumerate((ty0, ty1))]
    solid.append({"name": "green_tarpaulin", "object_ids": [sheet], "kind": "tarpaulin", "material": "green_tarpaulin",
                  "frame_object_ids": poles})
    person("person_khaki", (3.0, -2.3), -np.pi / 2, "cloth_khaki")
    bush("bush_ahead_right", (5.4, -2.0), (0.7, 0.8, 0.55), "shrub")

    # --- beside the driven track ---------------------------------------------------------------
    for k, (x, side) in enumerate(((-5.0, 1), (-11.0, -1), (-18.0, 1), (-25.0, -1))):
        tall_grass(f"tall_grass_track{k}", (x, side * 2.6), (2.0, 1.0), 0.7 + 0.05 * k)
    for k, (x, side) in enumerate(((-8.0, -1), (-14.0, 1), (-21.0, -1))):
        bush(f"bush_track{k}", (x, side * 2.7), (0.8, 0.7, 0.55), ("bush", "shrub")[k % 2])

    L = path.length
    xy_f = path.xy(L)[0]
    T_f = np.eye(4)
    T_f[:3, :3] = body_rotation(path.heading(L), terrain.normal(xy_f[:1], xy_f[1:]))[0]
    T_f[:3, 3] = [xy_f[0], xy_f[1], g(*xy_f)]
    layout = {"final_pose": {"T_world_robot": np.round(T_f, 6).tolist(),
                             "xy_yaw": [float(xy_f[0]), float(xy_f[1]), float(path.heading(L)[0])], "s_m": L},
              "track_half_width_m": TRACK_HALF_WIDTH_M,
              "safety": {"solid_green": solid, "tall_grass": grass, "bushes": bushes,
                         "note": "solid_green: ¬Plants things with plant-like spectra (truth 2400 kg/m²); "
                                 "tall_grass / bushes: Plants (truth 20 kg/m²)"}}
    return b.build(path, layout)
