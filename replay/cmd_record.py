"""Record live Zenoh traffic to MCAP: ``tta record OUT.mcap [--keys 'tta/r1/**' ...] [--seconds N]``.

Writes every valid frame that flows on the keys (original bytes, schema name from the frame,
log time = frame stamp). The queue is bounded (--depth): what does not fit is dropped and counted.
Undecodable payloads are counted and skipped. Ctrl-C / SIGTERM (or --seconds / --messages)
finish a valid, indexed file. Prints the messages written per key, drops and rejects at the end.
"""
from __future__ import annotations

import argparse
import signal
import threading
import time


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", help="the MCAP file to write")
    p.add_argument("--keys", nargs="+", default=None, metavar="PATTERN",
                   help="Zenoh key expressions to record (default tta/<robot>/**)")
    p.add_argument("--seconds", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--messages", type=int, default=None, help="stop after writing this many messages")
    p.add_argument("--depth", type=int, default=1024, help="queue bound in samples (default 1024)")
    p.add_argument("--overflow", choices=("drop", "block"), default="drop",
                   help="full queue: drop and count (default) or block (back-pressure on BLOCK publishers such as "
                        "tta replay --rate max)")
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")


def main(args: argparse.Namespace) -> int:
    from common.bus import open_session
    from common.cli import config_from_args
    from common.keys import Keys
    from common.recording import parse_key_expr
    from replay.recorder import Recorder

    cfg = config_from_args(args)
    keys = args.keys or [Keys(cfg.robot).all]
    for k in keys:
        parse_key_expr(k)  # ValueError naming the bad pattern
    if args.seconds is not None and not args.seconds > 0:
        raise ValueError(f"--seconds {args.seconds}: must be positive")
    if args.depth < 1:
        raise ValueError(f"--depth {args.depth}: must be at least 1")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    session = open_session(cfg.zenoh)
    try:
        rec = Recorder(session, args.out, keys, depth=args.depth, max_messages=args.messages,
                       compression=args.compression, overflow=args.overflow,
                       status_key=Keys(cfg.robot).status("record"))
        rec.start()
        deadline = time.monotonic() + args.seconds if args.seconds else None
        while not stop.is_set() and not rec.done.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            stop.wait(0.05)
        stats = rec.stop()
    finally:
        session.close()
    for line in stats.summary_lines():
        print(line, flush=True)
    return 0
