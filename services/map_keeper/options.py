"""Options of ``tta run map_keeper`` (``--opt key=value`` or ``[services.map_keeper]``).

Options that are fields of :class:`~services.map_keeper.keeper.KeeperSettings` land there through
:func:`common.options.settings_from`; the others are the service shell's.
"""
from __future__ import annotations

from typing import Literal

from common.options import ServiceOptions, option


class Options(ServiceOptions):
    data_dir: str | None = option(None, "", "directory of the persistent map (none: memory only, nothing persists)")
    fsync: Literal["always", "interval", "never"] = option("always", "", "when the map log is fsync'ed: every cloud, "
                                                           "every fsync_interval_s, or never")
    fsync_interval_s: float = option(0.5, "s", "fsync period under fsync=interval", gt=0)
    voxel_size_m: float = option(0.1, "m", "map voxel edge (a persisted map keeps its own)", gt=0)
    radius_m: float = option(60.0, "m", "voxels farther than this from the robot (horizontally) are evicted (0: off)", ge=0)
    horizon_s: float = option(0.0, "s", "voxels not seen for this long are evicted (0: off)", ge=0)
    evict_every_s: float = option(1.0, "s", "eviction check period, in cloud time", gt=0)
    compact_bytes: int = option(128 << 20, "bytes", "log size that triggers a snapshot", gt=0)
    p_lo: float = option(0.1, "", "per-observation Plants probability clipped below to this", ge=0, le=1)
    p_hi: float = option(0.9, "", "per-observation Plants probability clipped above to this", ge=0, le=1)
    logodds_clamp: float = option(4.0, "", "Plants log-odds clamped to ± this", gt=0)
    clearing: bool = option(True, "", "free-space clearing: voxels the beams keep passing through leave the map "
                            "(a person who walked away), porous vegetation stays")
    clear_range_m: float = option(20.0, "m", "voxels within this range of the sensor are tested for clearing", gt=0)
    clear_l_miss: float = option(0.75, "log-odds", "occupancy a voxel loses per scan that sees through it (a cloud "
                                 "with a return in it adds 1, at most 3)", gt=0)
    clear_l_remove: float = option(-1.0, "log-odds", "a voxel at or below this occupancy is removed")
    clear_every: int = option(2, "clouds", "clear with every n-th cloud's beams", ge=1)
    clear_after_s: float = option(1.0, "s", "a voxel hit this recently is never cleared (porous vegetation, which "
                                  "keeps returning some beams, would otherwise churn)", ge=0)
    beam_send_ratio: float = option(1.25, "", "a voxel the clearing tested but no cloud hit is sent in the next map "
                                    "update when its beam count (through + stopped) grew by this factor since it "
                                    "was last sent (1: at every change); the grid's permeability then lags the "
                                    "keeper's by at most that share of beams", ge=1)
    update_every: int = option(1, "clouds", "publish a map update after every n-th cloud", ge=1)
    depth: int = option(64, "clouds", "input FIFO depth (overflow dropped and counted; lossless within max_lag_ms)", ge=1)
    learned_densities: bool = option(False, "", "take the density estimator's confident vegetation densities "
                                     "(density/estimate) into Eq. 4 of the voxels from then on (docs/selfcal.md)")
