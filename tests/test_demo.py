"""End to end: `tta demo` on a 1-second park scenario runs every service that exists as its own
process, and its outputs and metrics are real (checked against the scenario's truth)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import ROOT

from common.graph import PIPELINE
from deploy.launcher import missing_services

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    try:
        from replay.sim.scenarios import SimParams  # noqa: F401
    except ModuleNotFoundError as e:
        pytest.skip(f"the scenario simulator is not available: {e}")
    out = tmp_path_factory.mktemp("demo")
    r = subprocess.run([sys.executable, "-m", "common.cli", "demo", "--seconds", "1", "--out", str(out / "demo"),
                        "--cache", str(out / "recordings"), "--no-progress"], cwd=ROOT, capture_output=True, text=True,
                       timeout=240)
    return r, out / "demo"


def test_demo_runs_the_pipeline_and_writes_metrics_with_the_required_keys(demo):
    r, out = demo
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-5000:]
    m = json.loads((out / "metrics.json").read_text())
    assert {"latency_ms", "dropped", "segmentation", "odometry", "paths", "grid"} <= set(m)
    assert {"p50", "p95", "p99"} <= set(m["latency_ms"])
    assert {"iou", "f1"} <= set(m["segmentation"]) and "drift_pct" in m["odometry"]
    assert {"alphas", "chosen"} <= set(m["paths"]) and "density_mae_kg_m2" in m["grid"]
    assert m["missing"] == missing_services(PIPELINE), "the demo must report exactly the services that do not exist"
    assert not m["crashed"] and sum(m["restarts"].values()) == 0, f"a service crashed: {m['crashed']}"
    assert "tta demo: scenario=park" in r.stdout and "segmentation Plants" in r.stdout
    for log in (out / "logs").glob("*.log"):
        assert "Traceback" not in log.read_text(errors="replace"), f"{log.name} has a traceback"


def test_every_running_stage_produced_output_and_the_metrics_are_numbers(demo):
    r, out = demo
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    scans = m["frames_in"].get("tta/r1/lidar/scan", 0)
    assert scans == 10, m["frames_in"]
    running = set(m["services"])
    if "lidar_odometry" in running:
        assert m["frames_out"]["odom_pose"] >= scans - 1
        assert m["odometry"]["drift_pct"] is not None and m["odometry"]["drift_pct"] >= 0 and m["odometry"]["poses"] >= scans - 1
    if {"lidar_odometry", "fusion"} <= running:
        assert m["frames_out"]["fusion_cloud"] >= 1
        seg = m["segmentation"]
        assert seg["iou"] is not None and 0.0 <= seg["iou"] <= 1.0 and seg["points"] > 1000, seg
    if "grid_publisher" in running:
        assert m["frames_out"]["grid"] >= 1 and m["grid"]["density_mae_kg_m2"] is not None
        assert (out / "grid.png").stat().st_size > 1000
    if "path_scorer" in running:
        assert m["frames_out"].get("paths_scores", 0) >= 1, "no scores came out"
        assert m["paths"]["chosen"] is not None and len(m["paths"]["alphas"]) >= 2
        assert all(0.0 <= a <= 1.0 for a in m["paths"]["alphas"])
        assert m["latency_ms"]["stage"] == "lidar_scan->paths_scores" and m["latency_ms"]["p50"] > 0
