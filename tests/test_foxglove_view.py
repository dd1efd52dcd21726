"""`tta view` as a real process: a WebSocket client speaking foxglove.websocket.v1 (the `websockets`
package; foxglove-sdk's server names that protocol ``foxglove.sdk.v1`` in the handshake, the same
messages under a new name, and accepts no other, so the client offers both as the Foxglove app does) sees the advertised channels and schemas, subscribes, and decodes the protobuf messages (with
the schema the server advertised, as Foxglove does) while a recording of pipeline outputs is replayed
onto Zenoh; a client that never reads does not stop the others; over TLS with the viewer's
credentials from `tta certs` the view works and the viewer still cannot put."""
from __future__ import annotations

import argparse
import base64
import json
import struct
import threading
import time

import numpy as np
import pytest
import zenoh
from conftest import Proc, free_port, wait_for
from test_foxglove_convert import ORDER, pipeline_frames

from common.codec import encode
from common.keys import Keys
from common.recording import RecordingWriter

websockets_sync = pytest.importorskip("websockets.sync.client", reason="websockets (dev dependency) is needed")

EXPECTED = {"/fusion/cloud": "foxglove.PointCloud", "/grid": "foxglove.Grid", "/camera/rgb": "foxglove.RawImage",
            "/camera/cube": "foxglove.RawImage", "/tf": "foxglove.FrameTransforms", "/paths": "foxglove.SceneUpdate",
            "/status": "tta.ViewStatus"}
#: what the client offers: the protocol's published name and the name foxglove-sdk's server answers to
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]


def write_recording(path, n: int, robot: str = "r1", n_points: int = 500):
    keys = Keys(robot)
    with RecordingWriter(path) as w:
        for i in range(n):
            f = pipeline_frames(i, robot, n_points)
            for t in ORDER:
                w.write(keys.topic(t), f[t])
    return path


def message_class(channel: dict):
    """The protobuf class of an advertised channel, built from its advertised FileDescriptorSet."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


class FoxgloveClient:
    """A minimal foxglove.websocket.v1 client: collects advertisements, subscribes, decodes messageData."""

    def __init__(self, url: str):
        self.ws = websockets_sync.connect(url, subprotocols=SUBPROTOCOLS, max_size=None, open_timeout=10,
                                          proxy=None, compression=None).__enter__()
        assert self.ws.subprotocol == "foxglove.sdk.v1"
        self.channels: dict[int, dict] = {}
        self.server_info = None
        self.subs: dict[int, dict] = {}
        self.received: dict[str, list] = {}

    def read_until(self, pred, timeout: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if pred():
                return True
            try:
                msg = self.ws.recv(timeout=max(0.01, min(0.5, deadline - time.monotonic())))
            except TimeoutError:
                continue
            self.on_message(msg)
        return bool(pred())

    def on_message(self, msg) -> None:
        if isinstance(msg, str):
            d = json.loads(msg)
            if d["op"] == "serverInfo":
                self.server_info = d
            elif d["op"] == "advertise":
                for ch in d["channels"]:
                    self.channels[ch["id"]] = ch
            return
        assert msg[0] == 0x01, f"unexpected binary opcode {msg[0]}"
        sub_id, _t = struct.unpack_from("<IQ", msg, 1)
        ch = self.subs[sub_id]
        payload = bytes(msg[13:])
        value = json.loads(payload) if ch["encoding"] == "json" else ch["class"].FromString(payload)
        self.received.setdefault(ch["topic"], []).append(value)

    def subscribe_all(self) -> None:
        subs = []
        for i, (cid, ch) in enumerate(sorted(self.channels.items())):
            info = dict(ch)
            if ch["encoding"] == "protobuf":
                info["class"] = message_class(ch)
            self.subs[i + 1] = info
            subs.append({"id": i + 1, "channelId": cid})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def close(self) -> None:
        self.ws.close()


def _start_view(spawn, port: int, *extra: str) -> Proc:
    view = spawn("view", "--port", str(port), "--robot", "r1", "--status-period", "0.3", *extra)
    assert view.wait_log("view listening", 30), view.log()
    return view


def test_view_advertises_foxglove_schemas_and_streams_decodable_messages_of_a_replay(spawn, session, tmp_path):
    from replay.player import play

    rec = write_recording(tmp_path / "outputs.mcap", 10)
    relay = spawn("run", "relay", "--opt", "input=tta/r1/lidar/scan", "--opt", "output=tta/r1/relay/out")
    port = free_port()
    view = _start_view(spawn, port)
    client = FoxgloveClient(f"ws://127.0.0.1:{port}")
    try:
        assert client.read_until(lambda: {c["topic"] for c in client.channels.values()} >= set(EXPECTED), 20), client.channels
        assert client.server_info["name"] == "tta r1"
        by_topic = {c["topic"]: c for c in client.channels.values()}
        for topic, schema in EXPECTED.items():
            ch = by_topic[topic]
            assert ch["schemaName"] == schema, ch
            assert ch["encoding"] == ("json" if topic == "/status" else "protobuf")
            if ch["encoding"] == "protobuf":
                assert ch["schemaEncoding"] == "protobuf" and message_class(ch).DESCRIPTOR.full_name == schema
        client.subscribe_all()
        time.sleep(0.3)  # the subscription reaches the server before the frames
        stats = play(session, rec, rate=1.0, progress=False, wait_matched_s=3.0)
        assert stats.total == 70 and not stats.no_subscriber, stats.summary_lines()

        last = pipeline_frames(9)

        def stamp(m) -> int:
            return m.seconds * 10**9 + m.nanos

        def everything():
            r = client.received
            return (all(r.get(t) for t in EXPECTED)
                    and stamp(r["/paths"][-1].deletions[0].timestamp) == last["paths_scores"].stamp_ns  # the newest
                    and stamp(r["/fusion/cloud"][-1].timestamp) == last["fusion_cloud"].stamp_ns
                    and "relay" in r["/status"][-1]["services"]  # the newest counters: every topic seen
                    and all(r["/status"][-1]["view"][t]["received"] >= 1 for t in ORDER))

        assert client.read_until(everything, 40), ({t: len(v) for t, v in client.received.items()},
                                                   client.received.get("/status", [])[-1:], view.log())
        r = client.received
        cloud = r["/fusion/cloud"][-1]
        assert cloud.frame_id == "lidar" and len(cloud.data) == 500 * cloud.point_stride
        assert [f.name for f in cloud.fields] == ["x", "y", "z", "density", "p_plants", "class"]
        grid = r["/grid"][-1]
        assert grid.column_count == 30 and [f.name for f in grid.fields] == list(last["grid"].layers)
        assert (r["/camera/rgb"][-1].width, r["/camera/rgb"][-1].encoding) == (80, "rgb8")
        assert (r["/camera/cube"][-1].width, r["/camera/cube"][-1].height) == (40, 30)
        pairs = {(t.parent_frame_id, t.child_frame_id) for m in r["/tf"] for t in m.transforms}
        assert {("world", "base"), ("base", "lidar"), ("lidar", "camera_cms"), ("lidar", "camera_rgb")} <= pairs
        paths = r["/paths"][-1]
        # scores and candidates arrive on their own threads: the newest scores are drawn with the newest
        # candidates, or the ones before when those came first
        assert len(paths.entities) == 5, (r["/status"][-1]["view"], view.log())
        assert paths.entities[2].texts[0].text.startswith("chosen")
        status = r["/status"][-1]
        assert status["robot"] == "r1" and status["services"]["relay"]["service"] == "relay"
        counts = status["view"]
        assert set(counts["fusion_cloud"]) == {"received", "published", "missed", "idle", "rejected"}
        for t in ORDER:
            assert 1 <= counts[t]["received"] and counts[t]["received"] + counts[t]["missed"] <= 10, (t, counts[t])
    finally:
        client.close()
    view.stop()
    assert view.p.returncode == 0 and "Traceback" not in view.log(), view.log()
    assert relay.alive()


def test_a_client_that_never_reads_does_not_stop_the_others_or_the_replay(spawn, session, tmp_path):
    """Big clouds replayed as fast as Zenoh takes them, one viewer stalled after subscribing: the
    replay ends, the reading viewer still gets the newest cloud, the view counts what it missed and
    converts no more than ``--max-rate`` allows."""
    from replay.player import play

    n = 40
    rec = write_recording(tmp_path / "big.mcap", n, n_points=40000)
    port = free_port()
    view = _start_view(spawn, port, "--backlog", "8", "--max-rate", "0.2")  # a conversion every 5 s at most
    stalled, reader = FoxgloveClient(f"ws://127.0.0.1:{port}"), FoxgloveClient(f"ws://127.0.0.1:{port}")
    try:
        for c in (stalled, reader):
            assert c.read_until(lambda c=c: len(c.channels) >= len(EXPECTED), 20), (c.channels, view.log())
            c.subscribe_all()
        time.sleep(0.3)
        stop = threading.Event()
        done: dict = {}

        def replay():
            done["stats"] = play(session, rec, rate="max", progress=False, wait_matched_s=3.0, stop=stop)

        t = threading.Thread(target=replay, daemon=True)
        t.start()
        t.join(180)  # the stalled client reads nothing all along
        assert not t.is_alive(), "the replay did not finish while a viewer stalled"
        assert done["stats"].total == 7 * n, done["stats"].summary_lines()
        stamp_last = pipeline_frames(n - 1)["fusion_cloud"].stamp_ns

        def newest_cloud():
            clouds = reader.received.get("/fusion/cloud", [])
            return clouds and clouds[-1].timestamp.seconds * 10**9 + clouds[-1].timestamp.nanos == stamp_last

        assert reader.read_until(newest_cloud, 60), ({t: len(v) for t, v in reader.received.items()}, view.log())
        assert reader.read_until(lambda: (s := reader.received.get("/status")) and
                                 s[-1]["view"]["fusion_cloud"]["received"] + s[-1]["view"]["fusion_cloud"]["missed"] >= 2,
                                 30), (reader.received.get("/status", [])[-1:], view.log())
        c = reader.received["/status"][-1]["view"]["fusion_cloud"]
        assert 1 <= c["received"] and c["received"] + c["missed"] <= n, c
        assert c["received"] <= n // 2, c  # --max-rate: the newest frame every 5 s, not every frame
        assert view.alive()
    finally:
        stalled.close()
        reader.close()
    view.stop()
    assert "Traceback" not in view.log(), view.log()


@pytest.fixture
def certs(tmp_path):
    from deploy.cmd_certs import main

    out = tmp_path / "certs"
    assert main(argparse.Namespace(out=str(out), subjects="router,vehicle,viewer", san=[], days=2)) == 0
    return out


def test_view_over_tls_with_the_viewer_credentials_sees_the_pipeline_but_cannot_put(certs, tmp_path):
    from test_deploy import _client

    from common.codec import encode

    z = certs / "zenoh"
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router = Proc(["router", "--zenoh-config", str(z / "router-tls.json5"), "--listen", endpoint])
    view = relay = None
    sessions = []
    port = free_port()
    try:
        assert router.wait_log("router listening", 20), router.log()
        relay = Proc(["run", "relay", "--mode", "client", "--connect", endpoint, "--zenoh-config", str(z / "vehicle-tls.json5"),
                      "--opt", "input=tta/r1/lidar/scan", "--opt", "output=tta/r1/relay/out"])
        view = Proc(["view", "--port", str(port), "--robot", "r1", "--status-period", "0.3", "--mode", "client",
                     "--connect", endpoint, "--zenoh-config", str(z / "viewer-tls.json5")])
        assert view.wait_log("view listening", 30), view.log()
        vehicle = _client(str(z / "vehicle-tls.json5"), endpoint)
        viewer = _client(str(z / "viewer-tls.json5"), endpoint)
        sessions += [vehicle, viewer]
        heard = []
        sub = vehicle.declare_subscriber("tta/r1/**", lambda s: heard.append(str(s.key_expr)))
        client = FoxgloveClient(f"ws://127.0.0.1:{port}")
        assert client.read_until(lambda: len(client.channels) >= len(EXPECTED))
        client.subscribe_all()
        keys = Keys("r1")
        f = pipeline_frames(0)

        def got_all():
            for t in ORDER:  # the vehicle publishes (again, until the view has them all)
                vehicle.put(keys.topic(t), encode(f[t]))
            return client.read_until(lambda: all(client.received.get(t) for t in EXPECTED)
                                     and any("relay" in s["services"] for s in client.received["/status"]), 1.0)

        assert wait_for(got_all, 30, interval=0.1), ({t: len(v) for t, v in client.received.items()}, view.log())
        client.close()
        # the viewer's credentials read; they never write, not even on the keys they may read
        heard.clear()
        for t in ("grid", "fusion_cloud", "lidar_scan"):
            viewer.put(keys.topic(t), b"from the viewer")
        viewer.put("tta/r1/relay/out", b"from the viewer")
        time.sleep(1.0)
        assert heard == [], f"the viewer's puts reached the vehicle: {heard}"
        vehicle.put(keys.topic("grid"), encode(f["grid"]))  # the vehicle's subscriber does hear the router
        assert wait_for(lambda: heard, 5) is not None and heard
        sub.undeclare()
    finally:
        for s in sessions:
            s.close()
        for p in (view, relay, router):
            if p is not None:
                p.stop()
    assert "Traceback" not in view.log(), view.log()
    np.testing.assert_equal(view.p.returncode, 0)


def test_view_on_a_port_in_use_says_so_and_exits_2(spawn):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        view = spawn("view", "--port", str(s.getsockname()[1]), "--robot", "r1")
        view.p.wait(30)
    assert view.p.returncode == 2, view.log()
    assert "cannot serve on 127.0.0.1" in view.log() and "Traceback" not in view.log()


def test_view_subscribes_a_robot_key_only_while_a_client_watches_a_channel_it_feeds(spawn, session):
    """Nobody watching: no Zenoh subscriber, so no frame leaves the robot for the view."""
    keys = Keys("r1")
    cloud_pub = session.declare_publisher(keys.topic("fusion_cloud"), congestion_control=zenoh.CongestionControl.BLOCK)
    grid_pub = session.declare_publisher(keys.topic("grid"))
    port = free_port()
    view = _start_view(spawn, port)
    try:
        time.sleep(1.0)
        assert not cloud_pub.matching_status.matching and not grid_pub.matching_status.matching
        client = FoxgloveClient(f"ws://127.0.0.1:{port}")
        assert client.read_until(lambda: len(client.channels) >= len(EXPECTED))
        cloud_id = next(cid for cid, c in client.channels.items() if c["topic"] == "/fusion/cloud")
        client.subs[1] = dict(client.channels[cloud_id], **{"class": message_class(client.channels[cloud_id])})
        client.ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": cloud_id}]}))
        assert wait_for(lambda: cloud_pub.matching_status.matching, 10), view.log()
        cloud_pub.put(encode(pipeline_frames(0)["fusion_cloud"]))
        assert client.read_until(lambda: client.received.get("/fusion/cloud"), 10), view.log()
        assert not grid_pub.matching_status.matching  # nobody watches /grid
        client.close()
        assert wait_for(lambda: not cloud_pub.matching_status.matching, 10), view.log()
    finally:
        cloud_pub.undeclare()
        grid_pub.undeclare()
    view.stop()
    assert "view_unsubscribed key=tta/r1/fusion/cloud" in view.log() and "Traceback" not in view.log()


def test_bench_stalled_viewer_attaches_a_view_and_a_client_that_never_reads(router, tmp_path):
    """deploy/foxglove/stalled.py (tta bench pipeline --viewer) around a feed that puts big clouds:
    the feed finishes, the view's CPU, RSS and counters come back, the view is stopped."""
    from common.bus import open_session
    from common.config import ZenohSettings
    from deploy.foxglove.stalled import StalledViewer

    keys = Keys("r1")
    frames = [encode(pipeline_frames(i, n_points=40000)["fusion_cloud"]) for i in range(20)]

    def feed(session, stop):
        pub = session.declare_publisher(keys.topic("fusion_cloud"))
        wait_for(lambda: pub.matching_status.matching, 10)
        for f in frames:
            pub.put(f)
            time.sleep(0.05)
        pub.undeclare()
        return "fed"

    s = open_session(ZenohSettings(mode="peer", connect=[router]))
    try:
        sv = StalledViewer(feed, router, tmp_path / "logs")
        assert sv(s, threading.Event()) == "fed"
    finally:
        s.close()
    r = sv.result
    assert set(r["channels"]) == set(EXPECTED), r
    assert r["cpu_s"] > 0 and r["rss_mb_max"] > 0
    c = r["counters"]["fusion_cloud"]
    assert c["received"] >= 1 and c["received"] + c["missed"] <= 20, c
    log = (tmp_path / "logs" / "view.log").read_text()
    assert "view_stopped" in log and "Traceback" not in log
