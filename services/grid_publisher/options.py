"""Options of ``tta run grid_publisher`` (``--opt key=value`` or ``[services.grid_publisher]``).

Options that are fields of :class:`~services.grid_publisher.grid.GridSettings` land there through
:func:`common.options.settings_from` (``tile_m`` and ``ground_min_hits`` in its ``ground``); the others are the service shell's.
"""
from __future__ import annotations

from common.options import ServiceOptions, option


class Options(ServiceOptions):
    footprint_clearing: bool = option(True, "", "cells the robot's footprint has covered (from its own poses) that the "
                                      "map knows nothing of are known traversed ground (density 0): the blind disc "
                                      "under the LiDAR is known where the robot has driven over it (footprint.py)")
    max_hz: float = option(12.0, "Hz", "at most this many grids a second on average (bursts of two allowed)", gt=0)
    pose_wait_s: float = option(0.1, "s", "a pose-only change waits this long for a map update before the timer publishes", ge=0)
    tick_hz: float = option(50.0, "Hz", "timer rate (held-back updates, pose-only changes, idle republish)", gt=0)
    idle_republish_s: float = option(1.0, "s", "an unchanged grid is republished this often", gt=0)
    size_m: float = option(40.0, "m", "edge of the square robot-centred grid", gt=0)
    resolution_m: float = option(0.1, "m", "cell edge", gt=0)
    unknown_kg_m2: float | None = option(None, "kg/m²", "density of cells never observed (none: the robot mass)", ge=0)
    unclassified_kg_m2: float | None = option(None, "kg/m²", "density of a cell whose column above the ground holds no "
                                              "spectral evidence, only points without a spectrum (none: unknown_kg_m2; "
                                              "the classified layer is 0 there)", ge=0)
    evidence_prior_points: float = option(8.0, "points", "pseudo-points of the unclassified density pooled with a "
                                          "column's spectral evidence: a column's spectra outweigh the unknown only "
                                          "once they are more than this many (a few mixed pixels on a grass top "
                                          "make no obstacle; 0: the evidence alone)", ge=0)
    geometric_cue: bool = option(True, "", "a column without spectral evidence whose voxels stop the LiDAR's beams "
                                 "like a solid surface (rock, trunk, wall, person seen only by the LiDAR) gets "
                                 "solid_kg_m2 instead of unclassified_kg_m2; porous vegetation lets beams through")
    solid_max_permeability: float = option(0.15, "", "at most this fraction of the beams aimed at the column's voxels "
                                           "went through them (the rest stopped in them)", ge=0, le=1)
    solid_min_beams: int = option(8, "beams", "and at least this many stopped in them", ge=1)
    solid_kg_m2: float = option(2400.0, "kg/m²", "density of such a column", ge=0)
    solid_evidence_min_beams: int = option(16, "beams", "a column WITH spectral evidence that stopped at least this "
                                           "many beams, at most solid_max_permeability through, is a solid too "
                                           "whatever its spectrum says (a green-painted post, a tarpaulin: the "
                                           "spectrum can be fooled, an opaque surface is not porous; 0: the "
                                           "spectral evidence decides)", ge=0)
    solid_neighbour_min_beams: int = option(4, "beams", "a column that stopped at least this many beams itself, at "
                                            "most solid_max_permeability through, is a solid too when one of its 8 "
                                            "neighbours passes the cue alone (the rim columns of a person, a post or "
                                            "a tarpaulin, which few beams reach; 0: each column alone)", ge=0)
    solid_core_min_beams: int = option(64, "beams", "... when that neighbour, passing the cue alone, stopped at least "
                                       "this many beams (a surface seen well; fewer made rims round the bushes that "
                                       "stop the beams like solids)", ge=0)
    robot_height_m: float | None = option(None, "m", "voxels wholly above this height over the ground do not count "
                                          "(none: robot_profile.height_m)", gt=0)
    ground_tol_m: float | None = option(None, "m", "fixed ground band (none: adaptive per tile)", ge=0)
    local_ground_m: float = option(0.3, "m", "a column whose lowest voxel lies up to this far above its tile's ground "
                                   "plane counts heights from that voxel (0: from the plane)", ge=0)
    min_hits: int = option(1, "hits", "voxels hit fewer times are ignored", ge=1)
    tile_m: float = option(5.0, "m", "edge of the ground-plane tiles", gt=0)
    ground_min_hits: int = option(2, "returns", "a column's ground point is its lowest voxel with at least this many "
                                  "returns, else its lowest (a lone return of range noise below the surface is not the ground)", ge=1)
    max_window_cells: int = option(4_000_000, "cells", "largest window a grid query may ask for", ge=1)
    keep_radius_m: float = option(65.0, "m", "the local map copy is pruned to this radius around the robot "
                                  "(at least 0.75 × size_m + 2 × tile_m)", gt=0)
    prune_every_s: float = option(5.0, "s", "prune period, in map time", gt=0)
    depth: int = option(64, "updates", "map update FIFO depth", ge=1)
    resync_timeout_s: float = option(2.0, "s", "how long a (re)start or a gap in map/update's seqs waits for the "
                                     "keeper's whole map (its map query)", gt=0)

    def resolved(self, cfg) -> Options:
        p = cfg.robot_profile
        return self.model_copy(update={
            "unknown_kg_m2": p.mass_kg if self.unknown_kg_m2 is None else self.unknown_kg_m2,
            "robot_height_m": p.height_m if self.robot_height_m is None else self.robot_height_m})
