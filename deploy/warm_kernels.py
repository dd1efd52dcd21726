"""Compile every numba kernel of the services once, into numba's on-disk cache (``__pycache__`` next to
each module): ``python -m deploy.warm_kernels`` (``make install`` and the Docker image run it).

Each service also warms its kernels in a background thread at start, but with a cold cache that
compiles for seconds of CPU (the grid publisher's ~9 s), and a frame arriving meanwhile waits: a
fresh clone's first tests, or a freshly started container, saw their first grid late by seconds.
Compiled here once, every later process only loads the cache (~0.1–0.7 s each). Prints what it warmed
and the CPU seconds each took.
"""
from __future__ import annotations

import sys
import time


def _keeper() -> None:
    from common.config import PAPER_CLASSES
    from services.map_keeper.keeper import warm_up

    warm_up(list(PAPER_CLASSES))


def _kernels(module: str):
    def run() -> None:
        import importlib

        importlib.import_module(module).warm_up()

    return run


#: (service, what compiles its kernels)
WARM = (("camera_calibration", _kernels("services.camera_calibration.kernels")),
        ("lidar_odometry", _kernels("services.lidar_odometry.kernels")),
        ("fusion", _kernels("services.fusion.segmentation")),
        ("map_keeper", _keeper),
        ("grid_publisher", _kernels("services.grid_publisher.kernels")),
        ("path_scorer", _kernels("services.path_scorer.scoring")))


def main() -> int:
    total = time.process_time()
    for name, run in WARM:
        t0 = time.process_time()
        run()
        print(f"warm_kernels service={name} cpu_s={time.process_time() - t0:.1f}", flush=True)
    print(f"warm_kernels done cpu_s={time.process_time() - total:.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
