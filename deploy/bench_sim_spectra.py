"""Plants segmentation on a scenario's own camera, per point and per class: ``tta bench sim-spectra --recording REC``.

``REC`` is a scenario recording (``tta sim``; ``tta demo`` caches it under ``out/recordings/``) with
``camera/raw``, ``lidar/scan`` and ``truth/labels``. Every ``--every``-th scan is paired with the raw
frame nearest in time; the frame goes through the camera calibration service's cube pipeline (the
profile's nominal spectral matrix, as in ``tta demo``) and the scan's points through the fusion's
projection, z-buffer and bilinear sampling (the scan is not deskewed: the offline pairing is for
spectra, not geometry). On the points that got a spectrum it scores Plants vs ¬Plants for the paper's
NDVI + Otsu (per scan, as the fusion runs it) and for the safety-first model (``--safety-model``,
default the shipped one), overall and as the share of each truth class called Plants. In seconds
what ``tta demo``'s ``segmentation`` takes minutes for, and without the live pipeline's timing.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--recording", required=True, help="scenario recording with camera/raw, lidar/scan, truth/labels")
    p.add_argument("--safety-model", default=None, help="safety model TOML (default: the shipped one)")
    p.add_argument("--every", type=int, default=2, help="use every n-th scan")
    p.add_argument("--save", default=None, metavar="OUT.npz",
                   help="also write the per-point spectra and labels (a labelled set tta fit-classes reads)")


def point_spectra(recording: Path, robot: str = "r1", every: int = 2) -> dict:
    """A labelled set of docs/design.md §4.2 (what ``tta fit-classes`` reads): per-point camera-band
    ``spectra`` (M, B), truth ``labels`` (M,) into ``classes``, ``wavelengths_nm``, and the ``scan`` seq (M,)."""
    from common.camera import default_profile
    from common.frames import CameraRaw, LidarScan, PointLabels
    from common.keys import Keys
    from common.recording import read_recording
    from services.camera_calibration.cube import CubePipeline
    from services.fusion.projection import spectra_on_points

    k = Keys(robot)
    keys = [k.topic("camera_raw"), k.topic("lidar_scan"), k.topic("truth_labels")]
    raws, scans, labels = {}, {}, {}
    for m in read_recording(recording, keys=keys, strict=False):
        f = m.frame()
        if isinstance(f, CameraRaw):
            raws[f.stamp_ns] = f
        elif isinstance(f, LidarScan):
            scans[f.seq] = f
        elif isinstance(f, PointLabels):
            labels[f.scan_seq] = f
    if not raws or not scans or not labels:
        raise ValueError(f"{recording}: needs camera/raw, lidar/scan and truth/labels "
                         f"({len(raws)} raw frames, {len(scans)} scans, {len(labels)} label frames)")
    prof = default_profile()
    pipe = CubePipeline(prof)
    stamps = np.array(sorted(raws))
    S, L, Q, names = [], [], [], None
    for seq in sorted(scans)[:: max(1, every)]:
        if seq not in labels or labels[seq].labels.shape[0] != scans[seq].points.shape[0]:
            continue
        sc, lab = scans[seq], labels[seq]
        fr = raws[int(stamps[np.argmin(np.abs(stamps - sc.stamp_ns))])]
        cube = pipe.process(fr.mosaic, fr.exposure_s, fr.gain, fr.bit_depth)
        idx, spec, _ = spectra_on_points(sc.points, cube.reflectance, cube.valid, pipe.K, prof.T_array(),
                                         pipe.distortion)
        S.append(spec)
        L.append(lab.labels[idx])
        Q.append(np.full(idx.size, seq, np.int32))
        names = list(lab.class_names)
    return {"spectra": np.concatenate(S), "labels": np.concatenate(L), "classes": names,
            "wavelengths_nm": prof.centres_nm(), "scan": np.concatenate(Q)}


def score_spectra(d: dict, safety_model: str | None = None) -> dict:
    from common.config import PAPER_CLASSES, PLANTS
    from services.fusion.indices import compute_metric
    from services.fusion.otsu import otsu_threshold
    from services.fusion.safe import SafetyModel
    from services.fusion.segmentation import DEFAULT_SAFETY_MODEL, METRIC_RANGE

    x, lab, names, wl = d["spectra"], d["labels"], list(d["classes"]), d["wavelengths_nm"]
    truth = np.isin(np.asarray(names)[lab], [c.name for c in PAPER_CLASSES if c.macro == PLANTS])
    v = compute_metric("ndvi", x, wl)
    ndvi = np.zeros(v.size, bool)
    for s in np.unique(d["scan"]):
        q = d["scan"] == s
        ndvi[q] = v[q] > otsu_threshold(v[q], value_range=METRIC_RANGE["ndvi"])
    model = SafetyModel.load(safety_model or DEFAULT_SAFETY_MODEL)
    safe = model.plants(x, wl)
    out = {"points": int(x.shape[0]), "plants_points": int(truth.sum()),
           "safety_model": str(safety_model or DEFAULT_SAFETY_MODEL.name)}
    for name, pred in (("ndvi_otsu", ndvi), ("safe", safe)):
        tp, fp, fn = int((pred & truth).sum()), int((pred & ~truth).sum()), int((~pred & truth).sum())
        out[name] = {"f1": round(2 * tp / max(2 * tp + fp + fn, 1), 4), "recall": round(tp / max(tp + fn, 1), 4),
                     "precision": round(tp / max(tp + fp, 1), 4),
                     "to_plants_by_class": {names[c]: round(float(pred[lab == c].mean()), 4) for c in np.unique(lab)}}
    return out


def main(args: argparse.Namespace) -> int:
    from common.bench_report import write_json

    d = point_spectra(Path(args.recording), args.robot or "r1", args.every)
    if args.save:
        np.savez_compressed(args.save, **{k: np.asarray(v) for k, v in d.items()})
    res = score_spectra(d, args.safety_model)
    print(f"{res['points']} points with a spectrum ({res['plants_points']} Plants) from {args.recording}")
    for m in ("ndvi_otsu", "safe"):
        r = res[m]
        cls = " ".join(f"{k}={v:.3f}" for k, v in r["to_plants_by_class"].items())
        print(f"  {m:9s} F1 {r['f1']:.4f} recall {r['recall']:.4f} precision {r['precision']:.4f} | called Plants: {cls}")
    write_json(args.json, {"bench": "sim-spectra", "recording": str(args.recording), **res})
    return 0
