"""Fuzz: thousands of random and mutated payloads at a running service. It stays alive, rejects
exactly the invalid ones (counted over its status queryable), and valid frames still flow after."""
from __future__ import annotations

import random

import msgpack
import numpy as np
import zenoh
from conftest import status_of, wait_for, wait_service
from test_runtime import scan

from common import frames as F
from common.codec import FrameError, decode, encode

N_PAYLOADS = 2400


def mutations(rng: random.Random, seeds: list[bytes]):
    """Yield payloads: truncated, bit-flipped, spliced, wrong types, random bytes, msgpack junk."""
    junk_values = [None, 1, -5, 3.5, "x", b"\x00", [], {}, [1, 2], {"dtype": "<f4"}, {"dtype": "<f4", "shape": [2], "data": b"1"}]
    while True:
        base = rng.choice(seeds)
        kind = rng.randrange(7)
        if kind == 0:
            yield base[: rng.randrange(len(base))]
        elif kind == 1:
            b = bytearray(base)
            for _ in range(rng.randint(1, 8)):
                i = rng.randrange(len(b))
                b[i] ^= 1 << rng.randrange(8)
            yield bytes(b)
        elif kind == 2:
            yield bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 200)))
        elif kind == 3:
            body = msgpack.unpackb(base, raw=False)
            key = rng.choice(list(body))
            body[key] = rng.choice(junk_values)
            yield msgpack.packb(body, use_bin_type=True)
        elif kind == 4:
            body = msgpack.unpackb(base, raw=False)
            del body[rng.choice(list(body))]
            yield msgpack.packb(body, use_bin_type=True)
        elif kind == 5:
            other = rng.choice(seeds)
            cut = rng.randrange(min(len(base), len(other)))
            yield base[:cut] + other[cut:]
        else:
            yield msgpack.packb(rng.choice(junk_values), use_bin_type=True)


def is_invalid(payload: bytes) -> bool:
    try:
        decode(payload, None, robot="r1")
        return False
    except FrameError:
        return True


def comparable(v):
    """A frame's value with arrays as (bytes, dtype, shape), so == compares contents."""
    if isinstance(v, np.ndarray):
        return (v.tobytes(), v.dtype.str, v.shape)
    if isinstance(v, dict):
        return {k: comparable(x) for k, x in v.items()}
    if hasattr(v, "__dict__"):
        return (type(v).__name__, comparable(v.__dict__))
    return v


def outcome(payload) -> tuple:
    try:
        f = decode(payload, None, robot="r1")
    except FrameError as e:
        return ("rejected", e.schema, e.field, e.reason)
    return ("ok", comparable(f))


def test_zero_copy_and_general_decoders_agree_on_every_fuzzed_payload():
    """decode() reads ``bytes`` through msgspec's zero-copy path and anything else through plain
    msgpack; both must accept the same frames with the same values and name the same error."""
    rng = random.Random(11)
    layers = {"density_kg_m2": np.ones((6, 5), np.float32), "known": np.zeros((6, 5), np.float32)}
    seeds = [encode(scan(seq, n=n)) for seq, n in ((1, 1), (2, 5), (3, 40))] + [
        encode(F.Grid(robot="r1", seq=4, stamp_ns=1, frame_id="world", origin_xy=np.zeros(2), resolution_m=0.1,
                      layers=layers, robot_xy_yaw=np.zeros(3))),
        encode(F.PathCandidates(robot="r1", seq=5, stamp_ns=1, frame_id="world", paths=np.zeros((2, 3, 2)),
                                n_poses=np.array([3, 2], np.int32))),
        encode(F.Status(robot="r1", seq=6, stamp_ns=1, frame_id="robot", service="x", extra={"a": {"b": [1, 2]}})),
        encode(F.Pose(robot="r1", seq=7, stamp_ns=1, frame_id="world", T_world_lidar=np.eye(4)))]
    gen = mutations(rng, seeds)
    kinds = set()
    for _ in range(3000):
        p = next(gen)
        fast, general = outcome(bytes(p)), outcome(bytearray(p))
        assert fast == general, (p[:80], fast[:4], general[:4])
        kinds.add(fast[0])
    assert kinds == {"ok", "rejected"}


def test_fuzzed_payloads_are_all_rejected_and_service_keeps_serving(spawn, session):
    proc = spawn("run", "relay", "--opt", "depth=10000", "--log-level", "ERROR")
    wait_service(session, "relay")
    rng = random.Random(1234)
    seeds = [encode(scan(i, n=rng.randint(0, 50))) for i in range(20)]
    invalid: list[bytes] = []
    for payload in mutations(rng, seeds):
        if is_invalid(payload):
            invalid.append(payload)
        if len(invalid) >= N_PAYLOADS:
            break
    pub = session.declare_publisher("tta/r1/relay/in", congestion_control=zenoh.CongestionControl.BLOCK)
    for p in invalid:
        pub.put(p)
    st = wait_for(lambda: (s := status_of(session, "relay")) and s["rejected"] >= len(invalid) and s, 60)
    assert st, f"status: {status_of(session, 'relay')}"
    assert st["rejected"] == len(invalid) and st["processed"] == 0 and st["dropped"] == 0 and st["errors"] == 0
    assert proc.alive()
    got: list[bytes] = []
    session.declare_subscriber("tta/r1/relay/out", zenoh.handlers.Callback(lambda s: got.append(s.payload.to_bytes()),
                                                                           indirect=False))
    for i in range(5):
        pub.put(encode(scan(100 + i)))
    assert wait_for(lambda: len(got) == 5, 10), f"valid frames after the fuzz: {len(got)}/5"
    assert [decode(g).seq for g in got] == [100, 101, 102, 103, 104]
    assert np.isfinite(decode(got[0]).points).all()
    assert "Traceback" not in proc.log()
