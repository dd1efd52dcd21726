"""Options of ``tta run density_estimator`` (``--opt key=value`` or ``[services.density_estimator]``);
the estimator's bounds are explained in services/density_estimator/core.py and docs/selfcal.md."""
from __future__ import annotations

from common.options import ServiceOptions, option


class Options(ServiceOptions):
    data_dir: str | None = option(None, "", "directory the estimate persists in (none: memory only)")
    reset: bool = option(False, "", "start from the class table, ignoring (and then overwriting) a saved estimate")
    freeze: bool = option(False, "", "keep the current estimate: measure and publish segments, learn nothing")
    segment_s: float = option(1.0, "s", "length of a drive segment", gt=0)
    speed_chord_s: float = option(0.5, "s", "the measured path length sums chords between poses this far apart, not every "
                                  "step (pose jitter makes every step longer; docs/selfcal.md, Measured speed; 0: every step)", ge=0)
    holdout_every: int = option(0, "segments", "keep every n-th usable segment aside to test predictions (0: none)", ge=0)
    prior_sd_kg_m2: float = option(40.0, "kg/m²", "prior standard deviation of every vegetation class's density", gt=0)
    meas_sd_kg: float = option(6.0, "kg", "noise of one segment's -m_R ln(alpha)", gt=0)
    min_kg_m2: float = option(1.0, "kg/m²", "lowest density a vegetation class may take", ge=0)
    max_kg_m2: float = option(400.0, "kg/m²", "highest density a vegetation class may take", gt=0)
    gate_sigma: float = option(3.0, "sd", "a segment whose innovation exceeds this many sd is rejected", gt=0)
    gate_after: int = option(5, "segments", "the innovation gate applies after this many accepted segments", ge=0)
    max_step_frac: float = option(0.25, "", "one segment moves an estimate by at most this fraction (+1 kg/m²)", gt=0)
    min_area_m2: float = option(10.0, "m²", "area a class must have been driven through to be confident", ge=0)
    confident_rel_sd: float = option(0.15, "", "confident when sd <= this × estimate (and min_area_m2 driven)", gt=0)
    min_cmd_m_s: float = option(0.3, "m/s", "segments commanded slower than this are not used (stops)", ge=0)
    max_cmd_change: float = option(0.1, "", "segments whose command changed by more than this fraction are not used", ge=0)
    alpha_min: float = option(0.3, "", "segments keeping less of their speed are not used (slip, stall)", gt=0)
    alpha_max: float = option(1.05, "", "segments keeping more than this are not used (bump, push)", gt=0)
    max_other_frac: float = option(0.25, "", "segments with more of their footprint over ¬Plants/unknown cells are not used",
                                   ge=0, le=1)
    fill_radius_m: float = option(0.5, "m", "a raised column without spectral evidence under the footprint takes the class "
                                  "mix of the columns with evidence within this radius (0: it counts as other)", ge=0)
    fill_max_kg_m2: float = option(1000.0, "kg/m²", "columns without evidence denser than this (the grid's solid columns) "
                                   "never borrow a class", ge=0)
    grid_wait_s: float = option(5.0, "s", "a segment waits this long for a grid of its time, then takes the latest", ge=0)
    save_every_s: float = option(5.0, "s", "write the estimate to data_dir at most this often", gt=0)
