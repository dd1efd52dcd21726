"""Options of ``tta run fusion`` (``--opt key=value`` or ``[services.fusion]``); the node's docstring
says how scans wait for their cubes."""
from __future__ import annotations

from typing import Literal

from common.options import ServiceOptions, option
from services.fusion.indices import METRICS


class Options(ServiceOptions):
    metric: Literal[METRICS] = option("ndvi", "", "vegetation metric (spectral index or distance)")
    method: Literal["safe", "index", "model"] = option("index", "", "index: the paper's normalised index around the "
                                                       "Otsu threshold; model: fitted class likelihoods; safe: the "
                                                       "open-set safety-first model (Plants only where a Plants class "
                                                       "explains the spectrum; not yet the default: it halves the "
                                                       "demo's Plants recall, docs/benchmarks.md)")
    safety_model: str | None = option(None, "", "safety model TOML for method=safe (none: the shipped fit; "
                                      "services/fusion/data/safety_muufl_camera.toml: also fitted on the demo "
                                      "camera's own plants, docs/benchmarks.md §7.1)")
    model: str | None = option(None, "", "class-model TOML (none: the shipped MUUFL fit)")
    index_width: float = option(0.2, "", "p(Plants) ramps from 0 to 1 over threshold ± this (index method)", gt=0)
    blue_nm: float | None = option(None, "nm", "surrogate blue band (none: the shortest band)", gt=0)
    threshold_alpha: float = option(0.2, "", "weight of each frame's Otsu threshold in the moving average", gt=0, le=1)
    initial_threshold: float | None = option(None, "", "threshold until frames give one (none: the model's, else the first frame's)")
    tolerance_ms: float = option(60.0, "ms", "a scan with no cube this close in time goes out without spectra", ge=0)
    hold_ms: float = option(100.0, "ms", "a scan waits at most this long (sensor time) for a cube of its time", ge=0)
    first_cube_wait_ms: float = option(3000.0, "ms", "before the camera's first frame, scans wait this long instead", ge=0)
    max_pending: int = option(8, "scans", "scans waiting for a cube at most (more: the oldest is fused now)", ge=1)
    startup_pending: int = option(64, "scans", "scans waiting for the camera's first frame at most", ge=1)
    cube_buffer: int = option(32, "cubes", "cubes held for late scans at most", ge=1)
    cube_keep: int = option(8, "cubes", "of those, the most that are older than the newest fused scan", ge=1)
    scan_depth: int = option(16, "scans", "scan input FIFO depth", ge=1)
    cube_depth: int = option(8, "cubes", "cube input FIFO depth", ge=1)
    prior_density_kg_m2: float | None = option(None, "kg/m²", "density of points without a spectrum (none: the densest class)", ge=0)
    zbuffer_cell_px: int = option(2, "px", "z-buffer cell edge", ge=1)
    zbuffer_tol_m: float = option(0.3, "m", "a point this much behind the nearest in its cell is occluded", ge=0)
    zbuffer_tol_rel: float = option(0.05, "", "... plus this fraction of the nearest depth in the cell", ge=0)
    saturated_fraction: float = option(0.5, "fraction", "a cube with more saturated valid pixels is rejected", ge=0, le=1)
    frame: Literal["lidar", "world"] = option("lidar", "", "frame of the published cloud's points")

    def resolved(self, cfg) -> Options:
        if self.prior_density_kg_m2 is not None:
            return self
        return self.model_copy(update={"prior_density_kg_m2": max(c.density_kg_m2 for c in cfg.classes)})
