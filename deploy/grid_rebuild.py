"""The map keeper and the grid publisher re-run offline on a run's recorded fusion clouds and poses,
in one process and without Zenoh: ``tta bench grid-truth --rebuild`` (deploy/bench_grid_truth.py).

A live run's grid depends on timing (which clouds the stages shed, when the ground is refitted, which
scan met which camera frame), so two live runs of one build differ by more than many changes make. The
rebuild feeds the same clouds and poses, in recorded order, through the real service objects (their
inboxes and handlers, :class:`common.service.Runner` without a session), a map update straight after
each cloud, with nothing shed and the ground refitted at every build: the same outputs and options
always give the same last grid, so two builds or two option sets compare on equal terms.
"""
from __future__ import annotations

from pathlib import Path

from common.codec import decode
from common.config import TtaConfig
from common.frames import Grid
from common.keys import Keys
from common.recording import read_recording
from common.service import Runner


def rebuild_last_grid(outputs: Path, cfg: TtaConfig | None = None, keeper_opts: dict | None = None,
                      grid_opts: dict | None = None) -> Grid | None:
    """The last grid the keeper and the grid publisher build from ``outputs``' ``fusion/cloud`` and
    ``odom/pose`` frames (a ``tta demo`` outputs.mcap), with the services' options ``keeper_opts`` /
    ``grid_opts`` (the ``--opt`` names); None when nothing was built."""
    from services.grid_publisher.node import GridPublisher
    from services.map_keeper.node import MapKeeperService

    cfg = cfg or TtaConfig()
    keys = Keys(cfg.robot)
    keeper = MapKeeperService(cfg, {"max_lag_ms": 0, **(keeper_opts or {})})
    grid = GridPublisher(cfg, {"max_lag_ms": 0, "max_hz": 1e6, **(grid_opts or {})})
    kr, gr = Runner.offline(keeper), Runner.offline(grid)
    grid.builder.refit.refit_s = 0.0  # refit at every build: no wall-clock schedule
    updates, grids = keeper._publishers["update"].sent, grid._publishers["grid"].sent
    pose_key, cloud_key = keys.topic("odom_pose"), keys.topic("fusion_cloud")
    fed = 0
    for m in read_recording(outputs, [pose_key, cloud_key]):
        if m.key == pose_key:
            kr.inbox.push("pose", m.data, 0)
            gr.inbox.push("odom_pose", m.data, 0)
        else:
            kr.inbox.push("cloud", m.data, 0)
        kr.drain()
        for u in updates[fed:]:
            gr.inbox.push("map_update", u[0], 0)
        fed = len(updates)
        gr.drain()
    keeper.close()
    return decode(grids[-1][0], Grid) if grids else None


def add_rebuild_arguments(p) -> None:
    """``--rebuild``, ``--grid-opt``, ``--keeper-opt`` of the benches that judge a grid (grid-truth, safety)."""
    p.add_argument("--rebuild", action="store_true",
                   help="judge the last grid the map keeper and grid publisher rebuild offline from the outputs' fusion "
                        "clouds and poses (deploy/grid_rebuild.py: deterministic, for comparing builds and options)")
    p.add_argument("--grid-opt", action="append", default=[], metavar="KEY=VALUE",
                   help="with --rebuild: a grid publisher option (repeatable)")
    p.add_argument("--keeper-opt", action="append", default=[], metavar="KEY=VALUE",
                   help="with --rebuild: a map keeper option (repeatable)")


def rebuilt_from_args(args) -> Grid | None:
    """:func:`rebuild_last_grid` of ``args.outputs`` with the options of :func:`add_rebuild_arguments`."""
    from common.cli import config_from_args
    from common.options import coerce_strings
    from deploy.cmd_run import parse_options
    from deploy.service_options import options_model

    def opts(service: str, pairs: list[str]) -> dict:
        return coerce_strings(options_model(service), parse_options(pairs))

    return rebuild_last_grid(Path(args.outputs), config_from_args(args), opts("map_keeper", args.keeper_opt),
                             opts("grid_publisher", args.grid_opt))
