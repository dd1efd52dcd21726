"""Benchmarks: ``tta bench <what> [options] --json OUT``. Each prints a table and writes JSON.

Speed and memory targets live here, never in timed unit tests. Each benchmark is one module with
``add_arguments(p)`` and ``main(args) -> int``.
"""
from __future__ import annotations

import argparse
import importlib

from common.bench_report import host_reference_ms, write_json

__all__ = ["BENCHES", "add_arguments", "host_reference_ms", "main", "write_json"]

#: benchmark -> module
BENCHES: dict[str, str] = {
    "codec": "common.bench_codec",
    "calibration": "deploy.bench_calibration",
    "segmentation": "deploy.bench_segmentation",
    "odometry": "deploy.bench_odometry",
    "map": "services.map_keeper.bench",
    "paths": "services.path_scorer.bench",
    "grid": "services.grid_publisher.bench",
    "pipeline": "deploy.bench_pipeline",
    "grid-truth": "deploy.bench_grid_truth",
    "selfcal": "deploy.bench_selfcal",
    "sim-spectra": "deploy.bench_sim_spectra",
    "safety": "deploy.bench_safety",
    "recording": "deploy.bench_recording",
    "sim": "replay.sim.bench",
    "ros2": "services.ros2_bridge.bench",
}


#: the common flags come after the benchmark's name, each benchmark takes those it uses (its COMMON_FLAGS)
COMMON_FLAGS: tuple[str, ...] = ()


def add_arguments(p: argparse.ArgumentParser) -> None:
    from common.cli import add_common_arguments_after_subcommand, verb_flags

    sub = p.add_subparsers(dest="bench", required=True, metavar="WHAT")
    for name, module_name in BENCHES.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as e:
            if e.name and module_name.startswith(e.name):
                continue
            raise
        sp = sub.add_parser(name, help=(module.__doc__ or "").strip().split("\n")[0],
                            description=(module.__doc__ or "").strip(),
                            formatter_class=argparse.RawDescriptionHelpFormatter)
        sp.add_argument("--json", default=None, help="write the results to this JSON file")
        module.add_arguments(sp)
        add_common_arguments_after_subcommand(sp, verb_flags(module))
        sp.set_defaults(_module=module)


def main(args: argparse.Namespace) -> int:
    return int(args._module.main(args) or 0)
