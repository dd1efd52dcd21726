"""Bounded lag with real processes over a real router: status answers under overload, a slow stage
sheds (and counts) instead of working through a backlog, every output carries its age, and a
stalled upstream makes the path scorer's output stale."""
from __future__ import annotations

import json
import threading
import time

import numpy as np
import zenoh
from conftest import status_of, wait_for, wait_service
from test_paths_service import _candidates, _grid
from test_runtime import scan

from common.codec import decode, encode, restamp
from common.frames import PathScores
from common.service import pack_origin, unpack_age_ms


def _status_round(session, timeout: float = 1.0) -> tuple[float, set[str]]:
    """(seconds until the wildcard status query finished, services that answered)."""
    t0 = time.monotonic()
    names = set()
    for r in session.get("tta/r1/status/*", timeout=timeout, priority=zenoh.Priority.REAL_TIME, express=True):
        if r.ok is not None:
            names.add(json.loads(r.ok.payload.to_bytes())["service"])
    return time.monotonic() - t0, names


def test_status_answers_within_a_second_while_stages_are_overloaded(spawn, session):
    """The odometry (which held Zenoh's receive thread with overflow=block) and a slow relay, both
    fed far beyond their capacity with 1 MB scans: every status round gets both answers in < 1 s."""
    spawn("run", "lidar_odometry", "--opt", "depth=4", "--opt", "max_lag_ms=250")
    spawn("run", "relay", "--opt", "input=tta/r1/lidar/scan", "--opt", "work_ms=300",
          "--opt", "max_lag_ms=250")
    for name in ("lidar_odometry", "relay"):
        wait_service(session, name, timeout=60)
    pub = session.declare_publisher("tta/r1/lidar/scan", congestion_control=zenoh.CongestionControl.BLOCK)
    frames = [encode(scan(i, n=40_000)) for i in range(4)]
    stop = threading.Event()
    sent = [0]

    def feed() -> None:  # 100 Hz of new scans (seq and stamp shifted: cheap, no re-encode)
        while not stop.is_set():
            k = sent[0]
            pub.put(restamp(frames[k % 4], k - k % 4, (k - k % 4) * 100_000_000),
                    attachment=pack_origin(time.time_ns()))
            sent[0] += 1
            time.sleep(0.01)

    t = threading.Thread(target=feed, daemon=True)
    t.start()
    rounds = []
    try:
        time.sleep(0.5)
        for _ in range(8):
            rounds.append(_status_round(session, timeout=1.0))
            time.sleep(0.1)
    finally:
        stop.set()
        t.join(5)
    assert sent[0] > 40, sent  # the feed itself was not held back for long
    slow = [(round(dt, 2), sorted(n)) for dt, n in rounds if dt >= 1.0 or n != {"lidar_odometry", "relay"}]
    assert not slow, f"status rounds slower than 1 s or incomplete: {slow} of {len(rounds)}"
    st = wait_for(lambda: (s := status_of(session, "relay")) and s["pending"] == 0 and s, 20)
    assert st and st["inputs"]["in"]["shed"] > 0, st  # overloaded: it shed instead of queueing


def test_slow_stage_sheds_its_oldest_inputs_counts_them_and_outputs_carry_their_age(spawn, session):
    proc = spawn("run", "relay", "--opt", "work_ms=100", "--opt", "max_lag_ms=250")
    wait_service(session, "relay")
    ages: list[float | None] = []
    seqs: list[int] = []

    def got(s: zenoh.Sample) -> None:
        ages.append(unpack_age_ms(s.attachment))
        seqs.append(decode(s.payload.to_bytes()).seq)

    session.declare_subscriber("tta/r1/relay/out", zenoh.handlers.Callback(got, indirect=False))
    pub = session.declare_publisher("tta/r1/relay/in", congestion_control=zenoh.CongestionControl.BLOCK)
    n = 40
    for i in range(n):  # 40 frames in 0.4 s (a 100 Hz stream) to a stage that handles 10 per second
        pub.put(encode(scan(i, n=50)), attachment=pack_origin(time.time_ns()))
        time.sleep(0.01)
    st = wait_for(lambda: (s := status_of(session, "relay")) and s["pending"] == 0 and s["received"] == n and s, 20)
    assert st, status_of(session, "relay")
    inp = st["inputs"]["in"]
    assert inp["shed"] > 0 and st["shed"] == inp["shed"], st
    assert inp["dropped"] == 0 and st["dropped"] == 0, st  # shed is not a loss
    assert st["processed"] + inp["shed"] == n, st
    assert wait_for(lambda: len(seqs) == st["processed"], 5)
    assert seqs[-1] == n - 1 and seqs == sorted(seqs)  # the newest is always kept, order kept
    # age of the newest input when published: bounded by the budget plus one frame's work, where a
    # backlog of 40 x 100 ms would have reached ~4 s
    assert all(a is not None and a >= 0 for a in ages), ages
    assert max(ages) < 1000, ages
    assert "shed service=relay input=in reason=lag_over_budget" in proc.log()


def test_lag_budget_zero_keeps_a_fifo_lossless(spawn, session):
    spawn("run", "relay", "--opt", "work_ms=50", "--opt", "max_lag_ms=0")
    wait_service(session, "relay")
    pub = session.declare_publisher("tta/r1/relay/in", congestion_control=zenoh.CongestionControl.BLOCK)
    for i in range(20):
        pub.put(encode(scan(i, n=50)))
    st = wait_for(lambda: (s := status_of(session, "relay")) and s["processed"] == 20 and s, 20)
    assert st and st["shed"] == 0 and st["dropped"] == 0, status_of(session, "relay")


def test_stalled_grid_makes_the_scores_stale(spawn, session):
    proc = spawn("run", "path_scorer", "--opt", "candidates_timeout_s=30", "--opt", "stale_after_ms=1500")
    wait_service(session, "path_scorer", timeout=60)
    assert proc.wait_log("kernel_ready", 60), proc.log()  # a first compile would make the first grid old
    got: list[PathScores] = []
    session.declare_subscriber("tta/r1/paths/scores", zenoh.handlers.Callback(
        lambda s: got.append(decode(s.payload.to_bytes(), PathScores)), indirect=False))
    pub_grid = session.declare_publisher("tta/r1/grid", congestion_control=zenoh.CongestionControl.BLOCK)
    pub_cand = session.declare_publisher("tta/r1/paths/candidates", congestion_control=zenoh.CongestionControl.BLOCK)
    pub_grid.put(encode(_grid()), attachment=pack_origin(time.time_ns()))
    assert wait_for(lambda: got, 15), proc.log()
    pub_cand.put(encode(_candidates(seq=1)))
    assert wait_for(lambda: any(s.candidates_seq == 1 for s in got), 10), proc.log()
    fresh = next(s for s in got if s.candidates_seq == 1)
    # stale_after_ms well above a loaded machine's put -> score -> poll -> put -> score (measured ≤ 0.12 s)
    assert not got[0].stale and not fresh.stale and fresh.grid_age_ms < 1500, (got[0], fresh)
    time.sleep(1.6)  # the grid publisher stalls: no new grid, candidates keep coming
    pub_cand.put(encode(_candidates(seq=2)))
    assert wait_for(lambda: any(s.candidates_seq == 2 for s in got), 10), proc.log()
    old = next(s for s in got if s.candidates_seq == 2)
    assert old.stale and old.grid_age_ms >= 1600, old
    np.testing.assert_allclose(old.alpha, fresh.alpha)  # same grid, same scores: only the flag differs
    # a new grid: fresh again
    pub_grid.put(encode(_grid(seq=1)), attachment=pack_origin(time.time_ns()))
    assert wait_for(lambda: any(s.grid_seq == 1 for s in got), 10)
    assert not next(s for s in got if s.grid_seq == 1).stale
    st = status_of(session, "path_scorer")
    assert st["extra"]["stale"] >= 1, st


def test_the_lag_budget_comes_from_the_option_then_the_environment_then_the_default(monkeypatch):
    from common.service import lag_budget_ms
    from services.relay.options import Options

    monkeypatch.delenv("TTA_MAX_LAG_MS", raising=False)
    assert lag_budget_ms(Options()) == 250.0
    monkeypatch.setenv("TTA_MAX_LAG_MS", "40")
    assert lag_budget_ms(Options()) == 40.0
    assert lag_budget_ms(Options(max_lag_ms=250)) == 250.0  # set explicitly: the option wins
