"""Start one service as this process: ``tta run <service> [--opt key=value ...]``.

Services: see ``tta run --help`` (the graph in common/graph.py). Options given with ``--opt``
override the config's ``[services.<name>]`` table; values are parsed as JSON when they parse.
"""
from __future__ import annotations

import argparse
import importlib
import json

from common.graph import NODES


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("service", choices=sorted(NODES), help="which service")
    p.add_argument("--opt", action="append", default=[], metavar="KEY=VALUE", help="service option (repeatable)")


def parse_options(items: list[str]) -> dict:
    out = {}
    for item in items:
        k, sep, v = item.partition("=")
        if not sep:
            raise ValueError(f"--opt {item!r}: expected KEY=VALUE")
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def main(args: argparse.Namespace) -> int:
    from common.cli import config_from_args
    from common.service import run_service

    cfg = config_from_args(args)
    module = importlib.import_module(NODES[args.service].module)
    return run_service(module.make_service(cfg, parse_options(args.opt)))
