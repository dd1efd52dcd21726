"""Event-driven grid publishing, through the real run loop's inbox and handler (no Zenoh): map updates
queued together give one grid once the queue is drained, a grid follows a lone map update at once,
the max_hz rate limit holds one back for the timer, and a pose-only change waits for the timer."""
from __future__ import annotations

import time

import numpy as np
from test_grid_core import sloped_ground, update

from common.codec import decode, encode
from common.config import TtaConfig
from common.frames import Grid, Pose
from common.geometry import make_T, rot_z
from common.service import Captured, Runner, unpack_origin
from services.grid_publisher.node import GridPublisher


def _runner(**opts) -> tuple[GridPublisher, Runner, Captured]:
    svc = GridPublisher(TtaConfig(), {"size_m": 8.0, **opts})
    r = Runner.offline(svc)
    return svc, r, svc._publishers["grid"]


def _pose(x, seq):
    return Pose(robot="r1", seq=seq, stamp_ns=seq + 1, frame_id="world", T_world_lidar=make_T(rot_z(0.0), [x, 0.0, 0.0]))


def test_map_updates_queued_together_give_one_grid_with_the_newest_origin_and_a_lone_one_a_grid_at_once():
    svc, r, pub = _runner(max_hz=1e6)  # no rate limit in practice
    ground, _, _ = sloped_ground(-4, 4, -4, 4)
    r.inbox.push("odom_pose", encode(_pose(0.0, 0)), 1)
    for k, part in enumerate(np.array_split(ground, 4)):
        r.inbox.push("map_update", encode(update(part, 0.0, seq=k)), 100 + k)
    r.drain()
    assert len(pub.sent) == 1 and svc.builds == 1 and svc.coalesced == 3
    g = decode(pub.sent[0][0], Grid)
    assert g.layers["known"].sum() > 0.9 * 80 * 80
    assert pub.sent[0][1] is not None  # the origin attachment of the newest map update
    r.inbox.push("map_update", encode(update(ground[:10], 2400.0, seq=4)), 200)
    r.drain()
    assert len(pub.sent) == 2 and svc.deferred == 0  # a lone update: published when handled, no timer needed


def test_map_updates_that_waited_past_the_lag_budget_are_applied_not_shed():
    """A shed map update would be a seq gap in the replica and cost a whole-map resync; the stage
    over its budget folds them into one build instead."""
    svc, r, pub = _runner(max_hz=1e6, max_lag_ms=1.0)
    ground, _, _ = sloped_ground(-4, 4, -4, 4)
    r.inbox.push("odom_pose", encode(_pose(0.0, 0)), 1)
    for k, part in enumerate(np.array_split(ground, 4)):
        r.inbox.push("map_update", encode(update(part, 0.0, seq=k)), 100 + k)
    time.sleep(0.05)  # every update has now waited 50 times the budget
    r.drain()
    c = svc.counters.per_input["map_update"]
    assert c.shed == 0 and svc.resyncs == 0 and svc.resync_failed == 0
    assert len(pub.sent) == 1 and svc.builds == 1 and svc.coalesced == 3
    assert decode(pub.sent[0][0], Grid).layers["known"].sum() > 0.9 * 80 * 80


def test_the_rate_limit_holds_a_grid_back_for_the_timer_and_a_pose_only_change_waits_for_it():
    svc, r, pub = _runner(max_hz=10.0, pose_wait_s=0.1)
    ground, _, _ = sloped_ground(-4, 4, -4, 4)
    r.inbox.push("odom_pose", encode(_pose(0.0, 0)), 1)
    r.inbox.push("map_update", encode(update(ground, 0.0, seq=0)), 100)
    r.drain()
    assert len(pub.sent) == 1
    r.inbox.push("map_update", encode(update(ground[:10], 2400.0, seq=1)), 101)
    r.drain()
    assert len(pub.sent) == 2 and svc.deferred == 0  # 1 ms after the last grid: a burst of two is allowed
    r.inbox.push("map_update", encode(update(ground[10:20], 2400.0, seq=2)), 102)
    r.drain()
    assert len(pub.sent) == 2 and svc.deferred == 1  # a third at once would exceed 10 Hz: the timer's
    svc.on_tick()
    assert len(pub.sent) == 2
    time.sleep(0.11)
    svc.on_tick()
    assert len(pub.sent) == 3 and not svc.map_pending
    time.sleep(0.1)  # the rate limit allows a grid again; now only the pose-only rule can hold one back
    r.inbox.push("map_update", encode(update(ground[20:30], 2400.0, seq=3)), 103)
    r.drain()
    assert len(pub.sent) == 4
    r.inbox.push("odom_pose", encode(_pose(0.5, 1)), 2)
    r.drain()
    svc.on_tick()
    assert len(pub.sent) == 4  # a map update came < pose_wait_s ago: it would carry the new pose
    time.sleep(0.12)
    svc.on_tick()
    assert len(pub.sent) == 5
    assert decode(pub.sent[-1][0], Grid).robot_xy_yaw[0] == 0.5


def test_a_grid_is_stamped_with_its_newest_map_data_not_the_newer_pose_it_is_centred_on():
    """The pose of the next scan often arrives before that scan's map update: a grid built then from
    the previous map must carry that map's stamp and latency origin, or the scan -> scores latency
    would count a grid that does not hold the scan yet."""

    svc, r, pub = _runner(max_hz=1e6)
    ground, _, _ = sloped_ground(-4, 4, -4, 4)
    r.inbox.push("odom_pose", encode(_pose(0.0, 0)), 10)
    r.drain()
    r.inbox.push("map_update", encode(update(ground, 0.0, seq=0)), 100)  # stamp_ns 0, origin 100
    r.drain()
    r.inbox.push("odom_pose", encode(_pose(0.5, 7)), 700)  # stamp_ns 8, newer than the map
    r.drain()
    svc.last_map_s = -1e18  # no map update is on its way: the pose-only change is built by the timer
    svc.on_tick()
    assert len(pub.sent) == 2
    for payload, att in pub.sent:
        assert decode(payload, Grid).stamp_ns == 0 and unpack_origin(att) == 100
    assert decode(pub.sent[1][0], Grid).robot_xy_yaw[0] == 0.5  # centred on the new pose all the same
    r.inbox.push("map_update", encode(update(ground[:10], 2400.0, seq=9)), 900)
    r.drain()
    g = decode(pub.sent[-1][0], Grid)
    assert g.stamp_ns == 9 and unpack_origin(pub.sent[-1][1]) == 900


def test_an_update_the_resynced_map_already_holds_leaves_the_queue_empty_for_the_next_build():
    """After a resync (the keeper's map as of seq 1), the queued seq 1 is skipped as held; it must not
    count as waiting forever, or every later update would wait for the timer instead of a build."""
    svc, r, pub = _runner(max_hz=1e6)
    ground, _, _ = sloped_ground(-4, 4, -4, 4)
    r.inbox.push("odom_pose", encode(_pose(0.0, 0)), 1)
    r.inbox.push("map_update", encode(update(ground[:50], 0.0, seq=0)), 100)
    r.drain()
    svc._map_seq, svc._after_sync = 1, True  # as a resync from the keeper as of seq 1 leaves it
    r.inbox.push("map_update", encode(update(ground[50:60], 0.0, seq=1)), 101)
    r.drain()
    assert svc.updates_already_held == 1 and svc._map_updates_waiting() == 0
    before = len(pub.sent)
    r.inbox.push("map_update", encode(update(ground[60:200], 0.0, seq=2)), 102)
    r.drain()
    assert len(pub.sent) == before + 1 and svc.deferred == 0  # built when handled, not left to the timer
