"""Recordings: `tta record` / `tta replay` as real processes over a real router, and the library
player/recorder on a real session. Data is made by the tests."""
from __future__ import annotations

import signal
import subprocess
import time

import numpy as np
import pytest
import zenoh
from conftest import Proc, status_of, wait_for

from common.codec import decode, encode
from common.frames import LidarScan, Pose
from common.recording import RecordingDamaged, RecordingReader, RecordingWriter, read_recording
from replay.player import play, remap_payload
from replay.recorder import Recorder


def scan(seq: int, n: int = 800, robot: str = "r1") -> LidarScan:
    rng = np.random.default_rng(seq)
    return LidarScan(robot=robot, seq=seq, stamp_ns=1_000_000_000 + seq * 50_000_000, frame_id="lidar",
                     points=rng.normal(size=(n, 3)).astype(np.float32), intensity=rng.random(n, np.float32),
                     point_time_s=np.linspace(0, 0.05, n, dtype=np.float32), ring=(np.arange(n) % 32).astype(np.uint16))


def pose(seq: int, robot: str = "r1") -> Pose:
    T = np.eye(4)
    T[0, 3] = 0.1 * seq
    return Pose(robot=robot, seq=seq, stamp_ns=1_000_000_000 + seq * 50_000_000 + 1, frame_id="world", T_world_lidar=T)


def frames(n: int) -> list[tuple[str, bytes]]:
    out = []
    for i in range(n):
        out.append(("tta/r1/lidar/scan", encode(scan(i))))
        out.append(("tta/r1/truth/pose", encode(pose(i))))
    return out


def write_file(path, items, chunk_size=1 << 20) -> None:
    with RecordingWriter(path, chunk_size=chunk_size) as w:
        for key, data in items:
            f = decode(data)
            w.write_encoded(key, f.schema_id, f.stamp_ns, data)


def content(path) -> list[tuple[str, str, int, bytes]]:
    return [(m.key, m.schema_id, m.log_time_ns, m.data) for m in read_recording(path)]


def run(args: list[str], router: str, timeout: float = 60.0) -> Proc:
    p = Proc(args + ["--connect", router])
    p.p.wait(timeout)
    return p


def wait_matched(pub, timeout=15.0) -> None:
    assert wait_for(lambda: pub.matching_status.matching, timeout), "the recorder's subscriber never matched"


def test_record_replay_record_round_trip_gives_the_same_frames_byte_for_byte(spawn, session, router, tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    items = frames(15)
    rec_a = spawn("record", str(a), "--keys", "tta/r1/**", "--messages", str(len(items)))
    assert rec_a.wait_log("recording path="), rec_a.log()
    pubs = {k: session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in dict(items)}
    for p in pubs.values():
        wait_matched(p)
    pubs["tta/r1/lidar/scan"].put(b"\xc1 not msgpack")  # counted and skipped, never written
    for key, data in items:
        pubs[key].put(data)
    rec_a.p.wait(30)
    assert rec_a.p.returncode == 0, rec_a.log()
    assert "rejected=1" in rec_a.log() and "dropped=0" in rec_a.log(), rec_a.log()
    got_a = content(a)
    assert [(k, d) for k, _, _, d in got_a] == items  # what flowed, in order, bytes untouched
    assert all(t == decode(d).stamp_ns for _, _, t, d in got_a)  # log time = frame stamp
    assert {s for _, s, _, _ in got_a} == {"tta.LidarScan/1", "tta.Pose/1"}

    rec_b = spawn("record", str(b), "--messages", str(len(items)))
    assert rec_b.wait_log("recording path="), rec_b.log()
    rep = spawn("replay", str(a), "--rate", "max", "--wait", "15", "--no-progress")
    rep.p.wait(60)
    rec_b.p.wait(30)
    assert rep.p.returncode == 0, rep.log()
    assert "frames=30" in rep.log() and "sent key=tta/r1/lidar/scan frames=15" in rep.log(), rep.log()
    assert "no subscriber" not in rep.log()
    assert content(b) == got_a
    assert "Traceback" not in rec_a.log() + rec_b.log() + rep.log()


def test_replay_returns_only_when_the_services_have_every_frame(spawn, session, tmp_path):
    """`tta replay` closes its session as soon as it is done; its end barrier (bus.barrier) must
    have seen every frame received by the service before that, so nothing is lost at the end."""
    from conftest import status_of, wait_service

    f = tmp_path / "big.mcap"
    write_file(f, [("tta/r1/lidar/scan", encode(scan(i, n=60_000))) for i in range(12)])  # 1.3 MB scans
    spawn("run", "relay", "--opt", "input=tta/r1/lidar/scan", "--log-level", "ERROR")
    wait_service(session, "relay")
    rep = spawn("replay", str(f), "--rate", "max", "--wait", "15", "--no-progress")
    assert rep.p.wait(60) == 0, rep.log()
    assert "confirmed_by=1" in rep.log(), rep.log()  # the relay answered after the last scan
    st = status_of(session, "relay")  # no waiting: the replay's exit already means delivered
    assert st["inputs"]["in"]["received"] == 12 and st["inputs"]["in"]["last_seq"] == 11, st


def test_sigterm_finishes_a_valid_indexed_recording(spawn, session, tmp_path):
    out = tmp_path / "s.mcap"
    rec = spawn("record", str(out), "--keys", "tta/r1/lidar/**")
    assert rec.wait_log("recording path="), rec.log()
    pub = session.declare_publisher("tta/r1/lidar/scan", congestion_control=zenoh.CongestionControl.BLOCK)
    wait_matched(pub)
    for i in range(10):
        pub.put(encode(scan(i)))
    assert rec.wait_log("recorded path=", 1.0) is False  # still running: no --seconds/--messages
    time.sleep(0.5)
    dt = rec.stop(signal.SIGTERM, timeout=10)
    assert rec.p.returncode == 0 and dt < 5, rec.log()
    assert "written key=tta/r1/lidar/scan messages=10" in rec.log(), rec.log()
    reader = RecordingReader(out)
    assert reader.indexed and reader.message_count() == 10
    assert [decode(m.data).seq for m in reader] == list(range(10)) and reader.report.complete


def test_replay_of_a_truncated_file_replays_the_readable_part_and_says_where_it_stopped(spawn, router, tmp_path):
    full, cut, got = tmp_path / "full.mcap", tmp_path / "cut.mcap", tmp_path / "got.mcap"
    items = frames(30)
    write_file(full, items, chunk_size=40_000)
    data = full.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    reader = RecordingReader(cut)
    readable = list(reader)
    assert not reader.indexed and not reader.report.complete and 0 < len(readable) < len(items)
    with pytest.raises(RecordingDamaged, match="stopped at byte"):
        list(read_recording(cut))
    rec = spawn("record", str(got), "--messages", str(len(readable)))
    assert rec.wait_log("recording path="), rec.log()
    # the replay as a Zenoh client, which sends all 35 frames and closes within ~40 ms: every frame
    # must have left before the close (the closing barrier, answered by the recorder's status);
    # before the recorder answered, the barrier returned at once and the recorder waited forever
    rep = spawn("replay", str(cut), "--rate", "max", "--wait", "15", "--no-progress", "--mode", "client")
    rep.p.wait(60)
    try:
        rec.p.wait(30)
    except subprocess.TimeoutExpired:
        pytest.fail(f"recorder still waiting\n--- recorder\n{rec.log()}\n--- replay\n{rep.log()}")
    assert rep.p.returncode == 1, rep.log()
    assert f"stopped at byte {reader.report.stopped_at_byte} of {len(data) * 2 // 3}" in rep.log(), rep.log()
    assert f"frames={len(readable)}" in rep.log()
    assert "Traceback" not in rep.log()
    assert [(k, d) for k, _, _, d in content(got)] == [(m.key, m.data) for m in readable] == items[: len(readable)]


def test_a_corrupted_chunk_behind_a_valid_index_stops_the_read_at_that_chunk(tmp_path):
    f = tmp_path / "c.mcap"
    items = frames(30)
    write_file(f, items, chunk_size=40_000)
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    reader = RecordingReader(f)
    got = list(reader)
    assert reader.indexed and not reader.report.complete and "crc" in reader.report.reason.lower()
    assert 0 < len(got) < len(items) and [(m.key, m.data) for m in got] == items[: len(got)]
    assert 0 < reader.report.stopped_at_byte <= len(data) // 2


def test_a_killed_recorder_leaves_a_file_whose_finished_chunks_replay(spawn, session, router, tmp_path):
    out = tmp_path / "k.mcap"
    rec = spawn("record", str(out), "--keys", "tta/r1/lidar/scan")
    assert rec.wait_log("recording path="), rec.log()
    pub = session.declare_publisher("tta/r1/lidar/scan", congestion_control=zenoh.CongestionControl.BLOCK)
    wait_matched(pub)
    sent = [encode(scan(i, n=5000)) for i in range(45)]  # ~110 kB each, 1 MB chunks: the last one unfinished
    for data in sent:
        pub.put(data)
    assert wait_for(lambda: out.stat().st_size > 2_500_000, 20), out.stat().st_size
    st = status_of(session, "record")  # what a replay's closing barrier waits for
    assert st is not None and st["received"] == len(sent) and st["dropped"] == 0, st
    rec.stop(signal.SIGKILL)
    reader = RecordingReader(out)
    got = [m.data for m in reader]
    assert not reader.indexed and not reader.report.complete
    assert 0 < len(got) <= len(sent) and got == sent[: len(got)]
    p = run(["replay", str(out), "--rate", "max", "--wait", "0.2", "--no-progress"], router)
    assert p.p.returncode == 1 and f"frames={len(got)}" in p.log(), p.log()
    assert "recording damaged" in p.log() and "Traceback" not in p.log()


def test_replay_with_no_subscriber_sends_anyway_and_says_so(router, tmp_path):
    f = tmp_path / "a.mcap"
    write_file(f, frames(3))
    p = run(["replay", str(f), "--rate", "max", "--wait", "0.3", "--no-progress"], router)
    assert p.p.returncode == 0, p.log()
    assert "no subscriber matched for: tta/r1/lidar/scan tta/r1/truth/pose" in p.log(), p.log()
    assert "no_subscriber key=tta/r1/lidar/scan frames=3" in p.log()


def test_player_follows_the_recorded_timing_scaled_by_rate_and_stamps_origin(session, tmp_path):
    f = tmp_path / "t.mcap"
    items = frames(11)  # stamps span 0.5 s
    write_file(f, items)
    arrivals: list[tuple[float, int]] = []
    from common.service import unpack_origin

    sub = session.declare_subscriber("tta/r1/lidar/scan", zenoh.handlers.Callback(
        lambda s: arrivals.append((time.monotonic(), unpack_origin(s.attachment))), indirect=False))
    try:
        stats = play(session, f, rate=2.0, keys=["tta/r1/lidar/**"], progress=False, wait_matched_s=5)
    finally:
        sub.undeclare()
    assert stats.sent == {"tta/r1/lidar/scan": 11} and stats.complete and not stats.no_subscriber
    assert len(arrivals) == 11
    span = arrivals[-1][0] - arrivals[0][0]
    assert span >= 0.25 - 0.01, f"rate 2.0 must take at least 0.25 s for 0.5 s of recording, took {span:.3f}"
    assert span < 2.0
    now = time.time_ns()
    assert all(0 < now - o < 30e9 for _, o in arrivals)  # wall-clock send time in the attachment


def test_player_filters_keys_and_remaps_the_robot(session, tmp_path):
    f = tmp_path / "a.mcap"
    write_file(f, frames(4))
    got: list[tuple[str, bytes]] = []
    sub = session.declare_subscriber("tta/**", zenoh.handlers.Callback(
        lambda s: got.append((str(s.key_expr), s.payload.to_bytes())), indirect=False))
    try:
        stats = play(session, f, rate="max", keys=["tta/r1/truth/**"], robot="r2", progress=False, wait_matched_s=5)
        assert wait_for(lambda: len(got) == 4, 5)
    finally:
        sub.undeclare()
    assert stats.sent == {"tta/r2/truth/pose": 4} and stats.remapped == 4
    assert {k for k, _ in got} == {"tta/r2/truth/pose"}
    assert [decode(d, Pose, robot="r2").seq for _, d in got] == [0, 1, 2, 3]
    assert remap_payload(b"\xc1", "r2") is None


def test_player_loops_until_max_passes_or_stop(session, tmp_path):
    import threading

    f = tmp_path / "l.mcap"
    write_file(f, frames(3))
    stats = play(session, f, rate="max", loop=True, max_passes=3, progress=False, wait_matched_s=0)
    assert stats.passes == 3 and stats.sent == {"tta/r1/lidar/scan": 9, "tta/r1/truth/pose": 9}
    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    t0 = time.monotonic()
    stats = play(session, f, rate=1.0, loop=True, progress=False, wait_matched_s=0, stop=stop)
    assert stats.stopped_early and time.monotonic() - t0 < 2.0
    assert stats.passes >= 2  # 0.1 s of recording per pass


def test_recorder_accounts_for_every_sample_with_a_tiny_queue(session, tmp_path):
    out = tmp_path / "q.mcap"
    rec = Recorder(session, out, ["tta/r1/lidar/scan"], depth=2).start()
    pub = session.declare_publisher("tta/r1/lidar/scan", congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        wait_matched(pub)
        for i in range(60):
            pub.put(encode(scan(i, n=20_000)))
        assert wait_for(lambda: rec.stats.received == 60, 10)
    finally:
        pub.undeclare()
        stats = rec.stop()
    assert stats.received == 60 and stats.total + stats.dropped == 60, stats
    seqs = [decode(m.data).seq for m in read_recording(out)]
    assert len(seqs) == stats.total and seqs == sorted(seqs)


def test_recorder_in_block_mode_loses_nothing_behind_a_block_publisher(session, tmp_path):
    out = tmp_path / "b.mcap"
    rec = Recorder(session, out, ["tta/r1/lidar/scan"], depth=2, overflow="block").start()
    pub = session.declare_publisher("tta/r1/lidar/scan", congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        wait_matched(pub)
        for i in range(60):
            pub.put(encode(scan(i, n=20_000)))
        assert wait_for(lambda: rec.stats.total == 60, 20), rec.stats
    finally:
        pub.undeclare()
        stats = rec.stop()
    assert stats.dropped == 0 and stats.queue_max <= 2
    assert [decode(m.data).seq for m in read_recording(out)] == list(range(60))


@pytest.mark.parametrize("args,text", [
    (["replay", "/nonexistent/x.mcap"], "does not exist"),
    (["replay", "{junk}", "--rate", "max"], "not an MCAP recording"),
    (["replay", "{good}", "--rate", "-1"], "--rate"),
    (["record", "{out}", "--keys", "tta/**/**/a*b"], "not a valid Zenoh key expression"),
])
def test_bad_input_gives_a_clear_error_and_exit_code_2(tmp_path, args, text):
    (tmp_path / "junk.mcap").write_bytes(b"definitely not mcap")
    write_file(tmp_path / "good.mcap", frames(1))
    args = [a.format(junk=tmp_path / "junk.mcap", good=tmp_path / "good.mcap", out=tmp_path / "o.mcap") for a in args]
    p = Proc(args + ["--connect", "tcp/127.0.0.1:1"])
    p.p.wait(30)
    assert p.p.returncode == 2, p.log()
    assert text in p.log() and "Traceback" not in p.log(), p.log()
