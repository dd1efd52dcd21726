"""Zenoh sessions: config builder (peer / client / router, explicit endpoints, no multicast)."""
from __future__ import annotations

import json
import logging
import time

import zenoh

from common.config import ZenohSettings
from common.keys import ALL_STATUS

log = logging.getLogger("tta.bus")


def zenoh_config(settings: ZenohSettings, extra: dict[str, str] | None = None) -> zenoh.Config:
    """A Zenoh config with explicit endpoints and multicast scouting off.

    Gossip scouting stays on for peers and routers: measured on zenoh 1.10.2, two peers connected
    to one router with gossip off on either side exchange nothing (the router does not broker
    peer-to-peer traffic); with gossip on they learn of each other through the router (no
    multicast involved). Clients always go through their router.
    """
    cfg = zenoh.Config.from_file(settings.config_file) if settings.config_file else zenoh.Config()
    cfg.insert_json5("mode", json.dumps(settings.mode))
    if settings.connect:
        cfg.insert_json5("connect/endpoints", json.dumps(settings.connect))
    if settings.listen:
        cfg.insert_json5("listen/endpoints", json.dumps(settings.listen))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false" if settings.mode == "client" else "true")
    for path, value in (extra or {}).items():  # a service's own needs (ros2_bridge: timestamping)
        cfg.insert_json5(path, value)
    return cfg


def open_session(settings: ZenohSettings, extra: dict[str, str] | None = None) -> zenoh.Session:
    """Open a session; the caller must ``close()`` it (a process with an open session never exits)."""
    try:
        zenoh.init_log_from_env_or("error")
    except Exception:  # already initialised in this process
        pass
    log.info("zenoh_open mode=%s connect=%s listen=%s", settings.mode, ",".join(settings.connect) or "-",
             ",".join(settings.listen) or "-")
    return zenoh.open(zenoh_config(settings, extra))


def wait_connected(session: zenoh.Session, timeout: float = 3.0) -> bool:
    """Wait until the session has a router or peer (True), or ``timeout`` seconds pass (False)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if list(session.info.routers_zid()) or list(session.info.peers_zid()):
            return True
        time.sleep(0.02)
    return False


def barrier(session: zenoh.Session, key_expr: str = ALL_STATUS, timeout_s: float = 2.0,
            linger_s: float = 0.3) -> int:
    """Block until everything this session has put so far has left it: a query sent after the puts
    on the same links and priority lane (Zenoh keeps order per link and lane) is answered by every
    queryable matching ``key_expr`` (the services' status queryables by default) only after they
    have received those puts, and the query's final answer arrives only after the router has read
    them. Returns the number of replies (0 is fine: nobody serves ``key_expr``).

    Why: a process that puts and closes its session at once can lose its last frames. Measured
    here: ``tta replay`` of a 1 s park recording over TLS through a router lost the last 1.3 MB
    scan in about 1 run of 7 (the close resets the connection while the router still has the
    scan's bytes unread).

    When nobody serves ``key_expr`` the query is finished in this session at once (measured: 1 ms,
    whether peer or client, with a router in between), which proves nothing about the puts; then
    the barrier lingers ``linger_s`` so the transmit queues empty before the caller closes (a
    `tta replay` to a subscriber with no status queryable lost its last frames that way)."""
    n = 0
    try:
        for r in session.get(key_expr, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                             timeout=timeout_s, priority=zenoh.Priority.DATA,
                             congestion_control=zenoh.CongestionControl.BLOCK):
            n += r.ok is not None
    except Exception as e:  # session closing or closed: nothing left to wait for
        log.debug("barrier_failed key=%s error=%r", key_expr, e)
    if n == 0 and linger_s > 0:
        time.sleep(linger_s)
    return n


def undeclare_all(entities) -> None:
    """Undeclare Zenoh entities (subscribers, queryables, publishers, tokens) in order; one that is
    already gone (session closed, undeclared twice) is skipped, so shutdown always finishes."""
    for e in entities:
        try:
            e.undeclare()
        except Exception:
            pass
