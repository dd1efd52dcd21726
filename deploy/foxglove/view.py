"""See a robot live in Foxglove: ``tta view [--port 8765] [--host 127.0.0.1] --robot R`` (+ the Zenoh flags).

A Foxglove WebSocket server (foxglove-sdk; the foxglove.websocket.v1 messages, which the SDK's server
negotiates under the name ``foxglove.sdk.v1``: current Foxglove apps offer it) republishing the
robot's Zenoh keys with Foxglove's own schemas (deploy/foxglove/translate.py lists the channels):
the fused cloud, the grid, the RGB image and a false-colour view of the cube, the transforms
world -> base -> lidar -> camera_<name>, the candidate paths coloured by alpha, and every service's
status counters (queried every ``--status-period`` s) as JSON on /status.

Latest-only toward the viewer, so a slow or stalled viewer never slows the pipeline:
- a key is subscribed only while a client subscribes to a channel it feeds (nobody watching: no
  traffic from the robot at all), with a Zenoh ``RingChannel(1)`` subscriber (never the default unbounded queue): while a
  frame is being converted, newer ones replace each other; the ones replaced are counted
  (``missed``, from seq gaps) per topic and shown on /status under ``view``;
- a frame whose Foxglove channels lost their last client meanwhile is not converted (``idle``);
- toward each client the SDK keeps at most ``--backlog`` messages and drops the oldest;
- a key is converted at most ``--max-rate`` times a second (5 Hz: a display needs no more), the newest
  frame each time, and the view runs at a lower CPU priority (``--nice`` 10): on the vehicle's own
  cores the pipeline's stages are scheduled first and the view takes what is left.

From another computer: run ``tta view`` there with the viewer's credentials from ``tta certs``
(``--zenoh-config certs/zenoh/viewer-tls.json5 --connect tls/VEHICLE:7447``); the router lets that
subject subscribe and query, read-only. docs/foxglove.md has the steps and the shipped layout.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import threading
import time
from dataclasses import asdict, dataclass

log = logging.getLogger("tta.view")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (0: any free one; default 8765)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1; 0.0.0.0 lets other computers connect, unencrypted)")
    p.add_argument("--status-period", type=float, default=1.0, metavar="S", help="query the services' status every S s")
    p.add_argument("--backlog", type=int, default=32, metavar="N",
                   help="messages the server buffers per client before dropping the oldest (default 32)")
    p.add_argument("--max-rate", type=float, default=5.0, metavar="HZ",
                   help="convert at most HZ frames per second per key, the newest each time (0: every frame; default 5)")
    p.add_argument("--nice", type=int, default=10, metavar="N",
                   help="lower the view's CPU priority by N (default 10), so on the vehicle's own cores the pipeline "
                        "comes first; 0 keeps it")
    p.add_argument("--lidar-mount", default="0,0,0", metavar="X,Y,Z[,R,P,Y]",
                   help="T_base_lidar: the LiDAR on the robot base, metres and degrees (default: base = LiDAR)")


@dataclass
class TopicCounters:
    """Per tta topic: ``received`` frames taken from the ring, ``published`` Foxglove messages
    logged, ``missed`` frames that never reached the view (replaced in the ring while it was busy or
    waiting out ``--max-rate``, or lost in transport: seq gaps), ``idle`` frames not converted because
    no client subscribed,
    ``rejected`` frames that did not decode."""

    received: int = 0
    published: int = 0
    missed: int = 0
    idle: int = 0
    rejected: int = 0
    last_seq: int = -1


class View:
    """The live view on an open Zenoh ``session``. A robot key is subscribed (one RingChannel(1)
    subscriber and one thread) only while some client subscribes to a Foxglove channel it feeds
    (checked every ``sync_period_s``), so a view nobody watches costs the pipeline nothing, also
    across a network; :meth:`stop` undeclares everything (the caller closes the session)."""

    def __init__(self, session, keys, channels: dict, T_base_lidar=None, status_period_s: float = 1.0,
                 sync_period_s: float = 0.2, max_rate_hz: float = 0.0):
        from deploy.foxglove.translate import SOURCES, Translator

        self.session, self.keys, self.channels = session, keys, channels
        self.translator = Translator(T_base_lidar)
        self.status_period_s = float(status_period_s)
        self.sync_period_s = float(sync_period_s)
        self.min_period_s = 1.0 / max_rate_hz if max_rate_hz > 0 else 0.0  # per key, between conversions
        self.counters = {t: TopicCounters() for t in SOURCES}
        self.lock = threading.Lock()  # the translator's state and the counters, across the topic threads
        self.stopping = threading.Event()
        self.subs: dict[str, object] = {}  # tta topic -> its Zenoh subscriber, while wanted
        self.subs_lock = threading.Lock()  # sync() against stop()
        self.threads: list[threading.Thread] = []

    def has_sinks(self, topic: str) -> bool:
        ch = self.channels.get(topic)
        return ch is not None and ch.has_sinks()

    def start(self) -> View:
        self.sync()
        t = threading.Thread(target=self._sync_loop, name="view-sync", daemon=True)
        self.threads.append(t)
        t.start()
        if self.status_period_s > 0 and "/status" in self.channels:
            t = threading.Thread(target=self._status_loop, name="view-status", daemon=True)
            self.threads.append(t)
            t.start()
        return self

    def sync(self) -> None:
        """Subscribe the robot keys whose Foxglove channels have a sink, undeclare the others."""
        import zenoh

        from deploy.foxglove.translate import FEEDS

        with self.subs_lock:
            self.threads = [t for t in self.threads if t.is_alive()]  # those of undeclared keys have ended
            for topic, outs in FEEDS.items():
                self._sync_one(topic, outs, zenoh)

    def _sync_one(self, topic: str, outs, zenoh) -> None:
        """Declare or undeclare one key's subscriber (under ``subs_lock``)."""
        want = any(self.has_sinks(o) for o in outs) and not self.stopping.is_set()
        sub = self.subs.get(topic)
        if want and sub is None:
            sub = self.session.declare_subscriber(self.keys.topic(topic), zenoh.handlers.RingChannel(1))
            self.subs[topic] = sub
            t = threading.Thread(target=self._loop, args=(topic, sub), name=f"view-{topic}", daemon=True)
            self.threads.append(t)
            t.start()
            log.info("view_subscribed key=%s", self.keys.topic(topic))
        elif not want and sub is not None:
            del self.subs[topic]
            try:
                sub.undeclare()  # its thread's recv raises: the thread ends
            except Exception:
                pass
            with self.lock:
                self.counters[topic].last_seq = -1  # what passes unwatched is not "missed"
            log.info("view_unsubscribed key=%s", self.keys.topic(topic))

    def _sync_loop(self) -> None:
        while not self.stopping.wait(self.sync_period_s):
            try:
                self.sync()
            except Exception as e:  # session closing
                if self.stopping.is_set():
                    return
                log.warning("view_sync_failed error=%r", e)

    def _loop(self, topic: str, sub) -> None:
        from common.codec import decode, header
        from deploy.foxglove.translate import MODELS

        c = self.counters[topic]
        next_at = 0.0
        while not self.stopping.is_set():
            wait = next_at - time.monotonic()
            if wait > 0 and self.stopping.wait(wait):  # the ring keeps the newest frame meanwhile
                return
            try:
                sample = sub.handler.recv()
            except Exception:  # undeclared: the view is stopping
                return
            payload = sample.payload.to_bytes()
            try:
                seq = header(payload).seq
            except Exception as e:
                with self.lock:
                    c.rejected += 1
                    n = c.rejected
                if n == 1 or n % 100 == 0:
                    log.warning("rejected topic=%s reason=%s total=%d", topic, str(e).replace(" ", "_")[:120], n)
                continue
            with self.lock:
                c.received += 1
                if c.last_seq >= 0 and seq > c.last_seq + 1:
                    c.missed += seq - c.last_seq - 1
                c.last_seq = seq
                if not self.translator.wanted(topic, self.has_sinks):
                    c.idle += 1
                    continue
            try:
                frame = decode(payload, MODELS[topic])
            except Exception as e:
                with self.lock:
                    c.rejected += 1
                    n = c.rejected
                if n == 1 or n % 100 == 0:
                    log.warning("rejected topic=%s seq=%d reason=%s total=%d", topic, seq,
                                str(e).replace(" ", "_")[:120], n)
                continue
            try:
                with self.lock:
                    msgs = self.translator.handle(topic, frame, self.has_sinks)
                for fx_topic, msg in msgs:
                    self.channels[fx_topic].log(msg)
                with self.lock:
                    c.published += len(msgs)
                next_at = time.monotonic() + self.min_period_s
            except Exception as e:  # a frame the conversion cannot draw: say so, keep going
                with self.lock:
                    c.rejected += 1
                    n = c.rejected
                if n == 1 or n % 100 == 0:
                    log.warning("convert_failed topic=%s seq=%d error=%r total=%d", topic, seq, e, n)

    def _status_loop(self) -> None:
        while not self.stopping.wait(self.status_period_s):
            if not self.has_sinks("/status"):
                continue
            services = {}
            try:
                for reply in self.session.get(self.keys.status("*"), timeout=max(0.2, min(2.0, self.status_period_s))):
                    if reply.ok is not None:
                        try:
                            d = json.loads(reply.ok.payload.to_bytes())
                            services[str(d.get("service", reply.ok.key_expr))] = d
                        except ValueError:
                            pass
            except Exception as e:  # session closing
                if self.stopping.is_set():
                    return
                log.warning("status_query_failed error=%r", e)
            self.channels["/status"].log({"robot": self.keys.robot, "services": services, "view": self.snapshot()})

    def snapshot(self) -> dict[str, dict]:
        with self.lock:
            return {t: {k: v for k, v in asdict(c).items() if k != "last_seq"} for t, c in self.counters.items()}

    def stop(self) -> None:
        from common.bus import undeclare_all

        self.stopping.set()
        with self.subs_lock:
            undeclare_all(list(self.subs.values()))
            self.subs.clear()
        for t in self.threads:
            t.join(timeout=2.0)


def main(args: argparse.Namespace) -> int:
    import foxglove

    from common.bus import open_session
    from common.cli import config_from_args
    from common.keys import Keys
    from deploy.foxglove.translate import make_channels, parse_mount

    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port {args.port}: expected 0..65535")
    if args.backlog < 1:
        raise ValueError(f"--backlog {args.backlog}: expected at least 1")
    if args.max_rate < 0:
        raise ValueError(f"--max-rate {args.max_rate}: expected 0 (every frame) or a rate in Hz")
    if args.nice < 0:
        raise ValueError(f"--nice {args.nice}: expected 0 or more (the view never raises its priority)")
    if args.nice:
        os.nice(args.nice)  # before any thread: they inherit it
    T_base_lidar = parse_mount(args.lidar_mount)
    cfg = config_from_args(args)
    keys = Keys(cfg.robot)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    context = foxglove.Context()
    channels = make_channels(context)
    try:
        server = foxglove.start_server(name=f"tta {cfg.robot}", host=args.host, port=args.port, context=context,
                                       message_backlog_size=args.backlog)
    except RuntimeError as e:  # port taken, address not ours: the user's to fix, no traceback
        raise ValueError(f"cannot serve on {args.host}:{args.port}: {e}") from None
    session = open_session(cfg.zenoh)
    view = None
    try:
        view = View(session, keys, channels, T_base_lidar, args.status_period, max_rate_hz=args.max_rate).start()
        print(f"view listening ws://{args.host}:{server.port} robot={cfg.robot} subprotocol=foxglove.sdk.v1 "
              f"channels={','.join(channels)}", flush=True)
        last = time.monotonic()
        while not stop.wait(1.0):
            if time.monotonic() - last >= 60:  # a line a minute: what the view got and missed
                last = time.monotonic()
                log.info("view_counters %s", json.dumps(view.snapshot(), separators=(",", ":")))
    finally:
        if view is not None:
            view.stop()
            log.info("view_stopped counters=%s", json.dumps(view.snapshot(), separators=(",", ":")))
        session.close()
        server.stop()
    return 0
