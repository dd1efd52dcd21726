"""Run a Zenoh router in this Python process: ``tta router --listen tcp/127.0.0.1:7447``.

Multicast and gossip scouting are off; peers and clients reach it by explicit endpoints.
Stops on SIGINT/SIGTERM.
"""
from __future__ import annotations

import argparse
import logging
import signal
import threading

from common.config import DEFAULT_ENDPOINT

log = logging.getLogger("tta.router")


def add_arguments(p: argparse.ArgumentParser) -> None:
    pass


def main(args: argparse.Namespace) -> int:
    from common.bus import open_session
    from common.config import load_config

    listen = args.listen or ([] if args.zenoh_config else [DEFAULT_ENDPOINT])
    cfg = load_config(args.config, robot=args.robot, mode="router", connect=args.connect or [], listen=listen,
                      config_file=args.zenoh_config)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = open_session(cfg.zenoh)
    try:
        log.info("router_up zid=%s listen=%s", session.zid(), ",".join(cfg.zenoh.listen))
        print(f"router listening on {','.join(cfg.zenoh.listen) or '(config)'}", flush=True)
        while not stop.wait(0.2):
            pass
    finally:
        session.close()
        log.info("router_down")
    return 0
