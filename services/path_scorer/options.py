"""Options of ``tta run path_scorer`` (``--opt key=value`` or ``[services.path_scorer]``)."""
from __future__ import annotations

from typing import Literal

from common.config import OBSTACLE_KG_M2
from common.options import ServiceOptions, option


class Options(ServiceOptions):
    unknown_kg_m2: float | None = option(None, "kg/m²", "density of cells outside the grid (none: the robot mass)", ge=0)
    candidates_timeout_s: float = option(1.0, "s", "candidates older than this are replaced by the built-in ones", gt=0)
    builtin: Literal["fan", "lattice"] = option("fan", "", "built-in candidates: the paper's seven arcs, or a two-stage lattice")
    builtin_length_m: float = option(6.0, "m", "length of the built-in candidates", gt=0)
    builtin_poses: int = option(56, "poses", "poses per built-in candidate", ge=2)
    lattice_n: int = option(200, "paths", "candidates of the built-in lattice", ge=1)
    veto_kg_m2: float | None = option(OBSTACLE_KG_M2, "kg/m²", "a candidate sweeping a cell at or above this density "
                                      "(beyond the cells under the robot) is blocked: never chosen, whatever its alpha "
                                      "(none: off, Eq. 7 alone)", gt=0)
    stale_after_ms: float = option(500.0, "ms", "scores computed on a grid whose sensor data is older are "
                                   "marked stale (PathScores.stale)", gt=0)

    def resolved(self, cfg) -> Options:
        return self.model_copy(update={"unknown_kg_m2": self.unknown_kg_m2 if self.unknown_kg_m2 is not None
                                       else cfg.robot_profile.mass_kg})
