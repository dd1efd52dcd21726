"""The run loop every tta process uses: subscribe → decode/validate → handle → publish.

A service subclasses :class:`Service`, declares its inputs (latest-only or bounded lossless FIFO),
outputs and queryables, and implements ``on_frame`` (and optionally ``on_tick``/``on_query``).
:func:`run_service` wires it to Zenoh:

- subscribers use a direct callback that only enqueues bytes (never an unbounded Zenoh queue) and
  never waits: Zenoh's receive thread also carries the status and liveliness traffic, so an input
  that held it (the former ``overflow='block'``) left ``tta status`` unanswered for 20 s in a soak;
  ``latest`` inputs keep the newest frame (older ones counted as ``skipped``), ``fifo`` inputs keep
  up to ``depth`` (on overflow the oldest goes, counted as ``dropped``); sequence gaps on fifo inputs also count as
  ``dropped`` (less the frames this service shed);
- lag budget (``max_lag_ms``, every service's option, default 250 ms; per input ``Input.max_lag_ms``):
  a stage is behind by how long the frame it would handle next has waited in its queue. A fifo
  input is lossless while that stays within the budget; beyond it, the frames that waited longer
  are shed (the newest is always kept, so the stage catches up instead of working through a
  backlog) and counted as ``shed`` per input, apart from ``dropped`` (losses: queue overflow,
  transport). The wait is this stage's own, not the frames' age, so an upstream lag does not make
  every stage shed. A burst fed faster than the stage works (a replay at full speed) sheds too: set
  ``max_lag_ms = 0`` where every frame must be handled however late (the tests do, through
  ``$TTA_MAX_LAG_MS``: :func:`lag_budget_ms`);
- every payload is decoded with the input's schema and the robot name; a bad one is counted as
  ``rejected`` with one WARNING line (schema, field, reason) and never reaches the handler;
- counters, a liveliness token ``tta/<robot>/health/<name>`` and a JSON status queryable
  ``tta/<robot>/status/<name>``;
- SIGINT/SIGTERM stop the loop, undeclare everything and close the session.

End-to-end latency travels in the Zenoh attachment (``origin_ns``, wall-clock ns when the sensor
frame entered the pipeline) so frame bytes are never rewritten: outputs inherit the origin of the
input being handled. Every output's attachment also carries ``age_ms`` (float32 after the origin,
:func:`unpack_age_ms`): how old, when it was published, the newest sensor data it was computed from
was (publish wall clock − its origin). This is the one place a consumer reads an output's age (it
needs no clock shared with the sensor); frames carry no age field.

Status replies go out at ``Priority.REAL_TIME``, express (ahead of bulk data on every link), and
``tta status`` queries at that priority too.
"""
from __future__ import annotations

import collections
import json
import logging
import os
import signal
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import zenoh
import zenoh.ext
from pydantic import BaseModel

from common.bus import open_session, undeclare_all
from common.codec import FrameError, decode, encode
from common.config import TtaConfig
from common.frames import Frame
from common.keys import Keys
from common.options import ServiceOptions, resolve, validate

_ATTACH = struct.Struct("<q")
_ATTACH_AGE = struct.Struct("<qf")  # origin_ns, age_ms


def pack_origin(origin_ns: int) -> bytes:
    """The attachment of a frame entering the pipeline (a sensor feed): its origin, age 0."""
    return _ATTACH.pack(int(origin_ns))


def pack_output(origin_ns: int, now_ns: int | None = None) -> bytes:
    """The attachment of a service's output: ``origin_ns`` and ``age_ms`` = now − origin (ms)."""
    now = time.time_ns() if now_ns is None else now_ns
    return _ATTACH_AGE.pack(int(origin_ns), max(0.0, (now - int(origin_ns)) / 1e6))


def _attachment_bytes(attachment: Any) -> bytes:
    """A sample's attachment (Zenoh ZBytes) or its bytes as bytes (b"" when absent)."""
    if attachment is None:
        return b""
    return bytes(attachment) if isinstance(attachment, bytes | bytearray) else attachment.to_bytes()


def unpack_age_ms(attachment: Any) -> float | None:
    """``age_ms`` of a service output's attachment (None when absent: a sensor feed, a foreign put)."""
    try:
        b = _attachment_bytes(attachment)
        return float(_ATTACH_AGE.unpack(b[:12])[1]) if len(b) >= 12 else None
    except Exception:
        return None


def unpack_origin(attachment: Any) -> int:
    """origin_ns from a sample attachment or its bytes (0 when absent or malformed)."""
    try:
        b = _attachment_bytes(attachment)
        return _ATTACH.unpack(b[:8])[0] if len(b) >= 8 else 0
    except Exception:
        return 0


class QueryError(Exception):
    """Raised by ``on_query`` for a bad request; becomes ``reply_err`` with this message."""


@dataclass
class Input:
    """One subscription. ``topic`` is a name of :data:`common.keys.TOPICS` (or set ``key``)."""

    topic: str = ""
    schema: type[Frame] | tuple[type[Frame], ...] | None = None
    mode: Literal["latest", "fifo"] = "latest"
    depth: int = 32  # overflow is dropped and counted (never back-pressure: see the module docstring)
    max_lag_ms: float | None = None  # fifo lag budget; None: the service's max_lag_ms option
    key: str | None = None
    raw: bool = False  # not a tta frame (e.g. ROS 2 CDR): the bytes go to Service.on_raw undecoded
    history: bool = False  # also fetch what late-detected zenoh-ext AdvancedPublishers cached (latched topics)


@dataclass
class Output:
    topic: str = ""
    key: str | None = None
    block: bool = False  # CongestionControl.BLOCK (lossless, back-pressure) instead of DROP
    express: bool = False
    priority: str = "DATA"


@dataclass
class InputCounters:
    received: int = 0
    rejected: int = 0
    queue_dropped: int = 0  # overflow of our bounded queue
    seq_gaps: int = 0  # frames missing between consecutive seq numbers (queue drops + transport losses)
    skipped: int = 0
    shed: int = 0  # fifo frames shed because this stage was further behind than its lag budget
    first_seq: int = -1  # seq of the first frame received (a loss before it is no seq gap)
    last_seq: int = -1

    @property
    def dropped(self) -> int:
        """Frames lost on this input: every queue drop (and every shed frame) also shows as a seq gap,
        so the larger of the queue drops and the gaps not explained by shedding."""
        return max(self.queue_dropped, self.seq_gaps - self.shed)


@dataclass
class Counters:
    received: int = 0
    processed: int = 0
    rejected: int = 0
    skipped: int = 0
    published: int = 0
    errors: int = 0
    shed: int = 0
    decode_cpu_s: float = 0.0  # thread CPU spent decoding/validating inputs (common.codec.decode)
    encode_cpu_s: float = 0.0  # thread CPU spent encoding outputs and handing them to Zenoh (put)
    pending: int = 0  # frames accepted and not yet handled (queued or being handled)
    latency_ms_last: float = 0.0
    e2e_ms_last: float = 0.0
    started: float = field(default_factory=time.time)
    latencies: collections.deque = field(default_factory=lambda: collections.deque(maxlen=1000))
    e2e: collections.deque = field(default_factory=lambda: collections.deque(maxlen=1000))
    per_input: dict[str, InputCounters] = field(default_factory=dict)

    @property
    def dropped(self) -> int:
        return sum(ic.dropped for ic in self.per_input.values())


def _p95(values: collections.deque) -> float:
    return float(np.percentile(np.fromiter(values, float), 95)) if values else 0.0


class Service:
    """Base of every tta process. Subclasses set ``name``, ``inputs``, ``outputs``, ``queryables``."""

    name: str = "service"
    inputs: dict[str, Input] = {}
    outputs: dict[str, Output] = {}
    queryables: dict[str, str] = {}  # name -> topic name of common.keys.QUERYABLES (or full key)
    tick_hz: float | None = None
    zenoh_extra: dict[str, str] = {}  # Zenoh config paths -> JSON5 values this service needs on its session

    #: the options model (services/<name>/options.py); None: the service takes no options
    options_model: type[BaseModel] | None = None

    def __init__(self, cfg: TtaConfig, options: dict[str, Any] | None = None):
        """``options`` (typed values, or --opt strings already coerced) override the config's
        ``[services.<name>]``; both are validated by the service's model (:class:`OptionsError`)."""
        self.cfg = cfg
        self.keys = Keys(cfg.robot)
        model = self.options_model or ServiceOptions
        self.options: Any = resolve(validate(self.name, [(f"[services.{self.name}]", cfg.service_options(self.name)),
                                                         ("--opt", options or {})], model), cfg)
        self.log = logging.getLogger(f"tta.{self.name}")
        self.counters = Counters()
        self.lock = threading.RLock()  # held around on_frame/on_tick/on_query
        self._publishers: dict[str, Any] = {}
        self.session: zenoh.Session | None = None  # set by the Runner before setup()
        self._origin_ns = 0
        self._newest_origin_ns = 0  # origin of the newest input handled: what a timer-driven output reflects

    # --- to implement -------------------------------------------------------------------------
    def setup(self) -> None:
        """Called once the session is open, before any frame arrives."""

    def warm_in_background(self, warm_up, *args) -> threading.Thread:
        """Run ``warm_up(*args)`` (compile or load a service's numba kernels: numba's first call in a
        process costs ~1 s of CPU even from its cache) in a daemon thread, so neither the liveliness
        token nor the first frame waits for it. Logs ``kernel_ready`` or ``kernel_warmup_failed``
        (never fatal: the first frame compiles again and reports)."""
        def run() -> None:
            try:
                warm_up(*args)
                self.log.info("kernel_ready service=%s", self.name)
            except Exception as e:
                self.log.error("kernel_warmup_failed service=%s error=%r", self.name, e)

        t = threading.Thread(target=run, name=f"{self.name}-warmup", daemon=True)
        t.start()
        return t

    def on_frame(self, input_name: str, frame: Frame) -> None:
        """Handle one valid frame; publish results with :meth:`publish`."""

    def on_tick(self) -> None:
        """Called at ``tick_hz`` when set."""

    def on_raw(self, input_name: str, payload: bytes) -> None:
        """Handle the bytes of a ``raw`` input; raise :class:`common.codec.FrameError` to reject them."""

    def on_query(self, name: str, params: dict[str, str], payload: bytes | None) -> bytes | Frame:
        """Answer a query on queryable ``name``; raise :class:`QueryError` for a bad request."""
        raise QueryError(f"{self.name} has no queryable {name}")

    def status_extra(self) -> dict[str, Any]:
        """Service-specific counters for the status reply."""
        return {}

    def close(self) -> None:
        """Called on shutdown (flush files etc.)."""

    # --- helpers for implementations ----------------------------------------------------------
    def publish(self, output: str, frame: Frame | bytes, origin_ns: int | None = None) -> None:
        t0 = time.thread_time()
        payload = frame if isinstance(frame, bytes | bytearray) else encode(frame)
        origin = self._origin_ns if origin_ns is None else origin_ns
        self._publishers[output].put(bytes(payload), attachment=pack_output(origin) if origin else None)
        self.counters.encode_cpu_s += time.thread_time() - t0
        self.counters.published += 1

    def query(self, queryable: str, params: str = "", timeout_s: float = 5.0) -> bytes | None:
        """The first reply's payload to a query of this robot's ``queryable`` (a name of
        common.keys.QUERYABLES) with ``params`` (``a=1;b=2``); None when nobody answers in time or
        the answer is an error (logged). For a replica that must catch up with its source."""
        if self.session is None:
            return None
        key = self.keys.queryable(queryable) + (f"?{params}" if params else "")
        deadline = time.monotonic() + timeout_s
        while True:  # a session just opened may not have learnt the queryable's route yet: no reply at once
            left = deadline - time.monotonic()
            try:
                for reply in self.session.get(key, timeout=max(left, 0.05)):
                    if reply.ok is not None:
                        return reply.ok.payload.to_bytes()
                    self.log.warning("query_error service=%s key=%s reply=%s", self.name, key,
                                     reply.err.payload.to_bytes()[:200])
                    return None
            except Exception as e:
                self.log.warning("query_failed service=%s key=%s error=%r", self.name, key, e)
                return None
            if time.monotonic() + 0.2 > deadline:
                return None
            time.sleep(0.2)

    def status(self) -> dict[str, Any]:
        c = self.counters
        return {
            "service": self.name, "robot": self.cfg.robot,
            "received": c.received, "processed": c.processed, "rejected": c.rejected, "dropped": c.dropped,
            "skipped": c.skipped, "shed": c.shed, "published": c.published, "errors": c.errors, "pending": c.pending,
            "latency_ms_last": round(c.latency_ms_last, 3), "latency_ms_p95": round(_p95(c.latencies), 3),
            "e2e_ms_last": round(c.e2e_ms_last, 3), "e2e_ms_p95": round(_p95(c.e2e), 3),
            "uptime_s": round(time.time() - c.started, 1),
            # codec CPU on this service's worker thread, s: decode+validate of inputs, encode+put of outputs
            "codec_cpu_s": {"decode": round(c.decode_cpu_s, 4), "encode": round(c.encode_cpu_s, 4)},
            "inputs": {k: {"received": v.received, "rejected": v.rejected, "dropped": v.dropped, "skipped": v.skipped,
                           "shed": v.shed, "first_seq": v.first_seq, "last_seq": v.last_seq}
                       for k, v in c.per_input.items()},
            "extra": self.status_extra(),
        }


#: environment default of every service's ``max_lag_ms`` where neither the config nor ``--opt`` sets it
LAG_ENV = "TTA_MAX_LAG_MS"


def lag_budget_ms(options: Any) -> float:
    """The lag budget of a service (ms, 0 = never shed): its ``max_lag_ms`` option when set in the
    config or by ``--opt``, else ``$TTA_MAX_LAG_MS`` when set, else the option's default (250).
    The test suite sets ``TTA_MAX_LAG_MS=0`` (tests/conftest.py): its feeds come in bursts on a loaded
    CI machine and check other things than shedding; the shedding tests set ``max_lag_ms`` themselves."""
    explicit = "max_lag_ms" in getattr(options, "model_fields_set", set())
    if not explicit and os.environ.get(LAG_ENV, "").strip():
        return float(os.environ[LAG_ENV])
    return float(getattr(options, "max_lag_ms", 250.0))


class _Inbox:
    """Bytes waiting for the worker: per input a deque; one condition for all."""

    def __init__(self, service: Service):
        self.s = service
        self.cond = threading.Condition()
        self.queues: dict[str, collections.deque] = {n: collections.deque() for n in service.inputs}
        self.order = list(service.inputs)
        default = lag_budget_ms(service.options)
        # per fifo input: the lag budget in s (0: never shed)
        self.max_lag_s = {n: (default if spec.max_lag_ms is None else float(spec.max_lag_ms)) / 1e3
                          for n, spec in service.inputs.items() if spec.mode == "fifo"}
        self.rr = 0
        self.stopping = False

    def push(self, name: str, payload: bytes, origin_ns: int) -> None:
        spec = self.s.inputs[name]
        ic = self.s.counters.per_input[name]
        with self.cond:
            q = self.queues[name]
            ic.received += 1
            self.s.counters.received += 1
            if spec.mode == "latest":
                if q:
                    q.clear()
                    ic.skipped += 1
                    self.s.counters.skipped += 1
                    self.s.counters.pending -= 1  # the replaced frame will never be handled
            elif len(q) >= spec.depth:  # full: the oldest goes (a loss), the newest is kept
                q.popleft()
                self.s.counters.pending -= 1
                ic.queue_dropped += 1
                if ic.queue_dropped == 1 or ic.queue_dropped % 100 == 0:
                    self.s.log.warning("dropped service=%s input=%s reason=queue_full depth=%d total=%d",
                                       self.s.name, name, spec.depth, ic.queue_dropped)
            q.append((payload, origin_ns, time.monotonic()))
            self.s.counters.pending += 1
            self.cond.notify_all()

    def done(self) -> None:
        """One popped frame has been handled."""
        with self.cond:
            self.s.counters.pending -= 1

    def _shed(self, name: str, q: collections.deque) -> None:
        """Shed the frames of fifo input ``name`` that waited longer than its lag budget, keeping the
        newest (called with the condition held)."""
        budget = self.max_lag_s.get(name, 0.0)
        if budget <= 0 or len(q) < 2:
            return
        now = time.monotonic()
        n = 0
        while len(q) > 1 and now - q[0][2] > budget:
            q.popleft()
            n += 1
        if n:
            ic = self.s.counters.per_input[name]
            before = ic.shed
            ic.shed += n
            self.s.counters.shed += n
            self.s.counters.pending -= n
            if before == 0 or before // 100 != ic.shed // 100:
                self.s.log.warning("shed service=%s input=%s reason=lag_over_budget max_lag_ms=%g shed=%d total=%d",
                                   self.s.name, name, budget * 1e3, n, ic.shed)

    def pop(self, timeout: float) -> tuple[str, bytes, int] | None:
        with self.cond:
            deadline = time.monotonic() + timeout
            while True:
                for i in range(len(self.order)):
                    name = self.order[(self.rr + i) % len(self.order)]
                    q = self.queues[name]
                    if q:
                        self._shed(name, q)
                        self.rr = (self.rr + i + 1) % len(self.order)
                        payload, origin, _ = q.popleft()
                        self.cond.notify_all()
                        return name, payload, origin
                left = deadline - time.monotonic()
                if left <= 0 or self.stopping:
                    return None
                self.cond.wait(left)


def _key(keys: Keys, topic: str, key: str | None, kind: str = "topic") -> str:
    if key:
        return key
    if "/" in topic:
        return topic
    return keys.topic(topic) if kind == "topic" else keys.queryable(topic)


def _params(query: zenoh.Query) -> dict[str, str]:
    try:
        return dict(query.parameters)
    except Exception:
        out = {}
        for part in str(query.parameters).split(";"):
            if part:
                k, _, v = part.partition("=")
                out[k] = v
        return out


class Captured:
    """An output of a service run without Zenoh (:meth:`Runner.offline`): ``sent`` keeps every
    (payload, attachment) it was given, in order."""

    def __init__(self) -> None:
        self.sent: list[tuple[bytes, bytes | None]] = []

    def put(self, payload, attachment=None) -> None:
        self.sent.append((bytes(payload), attachment))


class Runner:
    """Runs one :class:`Service` on a Zenoh session until stopped."""

    def __init__(self, service: Service, session: zenoh.Session | None = None):
        self.s = service
        self.session = session
        self.own_session = session is None
        self.stop_event = threading.Event()
        self.inbox = _Inbox(service)
        self._declared: list[Any] = []

    def _on_sample(self, name: str):
        def cb(sample: zenoh.Sample) -> None:
            try:
                self.inbox.push(name, sample.payload.to_bytes(), unpack_origin(sample.attachment))
            except Exception as e:  # never let a callback raise into Zenoh
                self.s.log.error("callback_failed service=%s input=%s error=%r", self.s.name, name, e)
        return cb

    def _on_query(self, name: str):
        s = self.s

        def cb(query: zenoh.Query) -> None:
            try:
                if name == "__status__":
                    reply: bytes | Frame = json.dumps(s.status()).encode()
                else:
                    payload = query.payload.to_bytes() if query.payload is not None else None
                    with s.lock:
                        reply = s.on_query(name, _params(query), payload)
                data = reply if isinstance(reply, bytes | bytearray) else encode(reply)
                # status replies carry this service's own key: replies to a wildcard query
                # (tta/<robot>/status/*) that all used the query's key would be consolidated into one
                if name == "__status__":  # control traffic: ahead of bulk data on every link
                    query.reply(s.keys.status(s.name), bytes(data), priority=zenoh.Priority.REAL_TIME, express=True)
                else:
                    query.reply(query.key_expr, bytes(data))
            except QueryError as e:
                s.log.warning("query_rejected service=%s queryable=%s reason=%s", s.name, name, e)
                query.reply_err(str(e).encode())
            except Exception as e:
                s.log.error("query_failed service=%s queryable=%s error=%r", s.name, name, e)
                try:
                    query.reply_err(f"internal error: {e!r}".encode())
                except Exception:
                    pass
        return cb

    @classmethod
    def offline(cls, service: Service) -> Runner:
        """``service``'s inbox and handler without a session, set up as :meth:`start` does them
        (counters, ``setup()``), every output a :class:`Captured`: feed it with ``inbox.push`` and
        :meth:`drain`, read ``service._publishers[name].sent`` (tests; deploy/grid_rebuild.py)."""
        r = cls(service, session=None)
        for name in service.inputs:
            service.counters.per_input[name] = InputCounters()
        service.setup()
        service._publishers = {name: Captured() for name in service.outputs}
        return r

    def drain(self) -> None:
        """Handle every frame waiting in the inbox, oldest first (an offline runner's step)."""
        while (item := self.inbox.pop(0.0)) is not None:
            self.handle(*item)

    def start(self) -> None:
        s = self.s
        if self.session is None:
            self.session = open_session(s.cfg.zenoh, s.zenoh_extra)
        z = self.session
        for name in s.inputs:
            s.counters.per_input[name] = InputCounters()
        s._publishers = {}
        for name, out in s.outputs.items():
            s._publishers[name] = z.declare_publisher(
                _key(s.keys, out.topic, out.key),
                congestion_control=zenoh.CongestionControl.BLOCK if out.block else zenoh.CongestionControl.DROP,
                priority=getattr(zenoh.Priority, out.priority), express=out.express)
        s.session = z  # for services that declare more than inputs/outputs (a bridge's tokens), and query()
        s.setup()
        for name, spec in s.inputs.items():
            handler = zenoh.handlers.Callback(self._on_sample(name), indirect=False)
            if spec.history:
                sub = zenoh.ext.declare_advanced_subscriber(
                    z, _key(s.keys, spec.topic, spec.key), handler,
                    history=zenoh.ext.HistoryConfig(detect_late_publishers=True))
            else:
                sub = z.declare_subscriber(_key(s.keys, spec.topic, spec.key), handler)
            self._declared.append(sub)
        for name, topic in s.queryables.items():
            self._declared.append(z.declare_queryable(_key(s.keys, topic, None, "queryable"), self._on_query(name)))
        self._declared.append(z.declare_queryable(s.keys.status(s.name), self._on_query("__status__")))
        self._declared.append(z.liveliness().declare_token(s.keys.health(s.name)))
        s.log.info("started service=%s robot=%s inputs=%s outputs=%s", s.name, s.cfg.robot,
                   ",".join(s.inputs) or "-", ",".join(s.outputs) or "-")

    def handle(self, name: str, payload: bytes, origin_ns: int) -> None:
        s, c = self.s, self.s.counters
        spec = s.inputs[name]
        ic = c.per_input[name]
        if spec.raw:
            # a raw input is where data enters the pipeline: its origin is now (an attachment on it is
            # not ours: rmw_zenoh's starts with its sequence number); no decode, no seq bookkeeping
            self._dispatch(name, ic, lambda: s.on_raw(name, payload), time.time_ns(), "")
            return
        t0 = time.thread_time()
        try:
            frame = decode(payload, spec.schema, robot=s.cfg.robot)
        except FrameError as e:
            self._rejected(name, ic, e)
            return
        finally:
            c.decode_cpu_s += time.thread_time() - t0
        if spec.mode == "fifo" and ic.last_seq >= 0 and frame.seq > ic.last_seq + 1:
            ic.seq_gaps += frame.seq - ic.last_seq - 1
        if ic.first_seq < 0:
            ic.first_seq = frame.seq
        ic.last_seq = frame.seq
        s._newest_origin_ns = max(s._newest_origin_ns, origin_ns)
        self._dispatch(name, ic, lambda: s.on_frame(name, frame), origin_ns, f" seq={frame.seq}")

    def _rejected(self, name: str, ic: InputCounters, e: FrameError) -> None:
        s = self.s
        ic.rejected += 1
        s.counters.rejected += 1
        s.log.warning("rejected service=%s input=%s schema=%s field=%s reason=%s", s.name, name, e.schema, e.field,
                      json.dumps(e.reason))

    def _dispatch(self, name: str, ic: InputCounters, call, origin_ns: int, what: str) -> None:
        """Run one handler ``call`` under the service lock with ``origin_ns`` as the latency origin of
        what it publishes; count it processed, rejected (FrameError) or an error; time it."""
        s, c = self.s, self.s.counters
        t0 = time.perf_counter()
        s._origin_ns = origin_ns
        try:
            with s.lock:
                call()
            c.processed += 1
        except FrameError as e:  # semantic rejection raised by the handler
            self._rejected(name, ic, e)
        except Exception as e:
            c.errors += 1
            s.log.error("handler_failed service=%s input=%s%s error=%r", s.name, name, what, e)
        finally:
            c.latency_ms_last = (time.perf_counter() - t0) * 1e3
            c.latencies.append(c.latency_ms_last)
            if origin_ns and what:  # end-to-end latency only for frames (a raw input's origin is now)
                c.e2e_ms_last = (time.time_ns() - origin_ns) / 1e6
                c.e2e.append(c.e2e_ms_last)
            s._origin_ns = 0

    def loop(self) -> None:
        s = self.s
        period = 1.0 / s.tick_hz if s.tick_hz else None
        next_tick = time.monotonic() + (period or 0)
        while not self.stop_event.is_set():
            timeout = 0.1 if period is None else max(0.0, min(0.1, next_tick - time.monotonic()))
            item = self.inbox.pop(timeout)
            if item is not None:
                try:
                    self.handle(*item)
                finally:
                    self.inbox.done()
            if period is not None and time.monotonic() >= next_tick:
                next_tick += period
                if next_tick < time.monotonic():
                    next_tick = time.monotonic() + period
                try:
                    s._origin_ns = s._newest_origin_ns  # outputs of a tick carry the newest data's origin
                    with s.lock:
                        s.on_tick()
                except Exception as e:
                    s.counters.errors += 1
                    s.log.error("tick_failed service=%s error=%r", s.name, e)
                finally:
                    s._origin_ns = 0

    def stop(self, *_: Any) -> None:
        self.stop_event.set()
        with self.inbox.cond:
            self.inbox.stopping = True
            self.inbox.cond.notify_all()

    def shutdown(self) -> None:
        s = self.s
        undeclare_all(reversed(self._declared))
        self._declared.clear()
        undeclare_all(s._publishers.values())
        try:
            s.close()
        except Exception as e:
            s.log.error("close_failed service=%s error=%r", s.name, e)
        if self.own_session and self.session is not None:
            self.session.close()
        s.log.info("stopped service=%s received=%d processed=%d rejected=%d dropped=%d published=%d", s.name,
                   s.counters.received, s.counters.processed, s.counters.rejected, s.counters.dropped,
                   s.counters.published)


def run_service(service: Service, install_signals: bool = True) -> int:
    """Run ``service`` until SIGINT/SIGTERM; returns the process exit code."""
    runner = Runner(service)
    if install_signals:
        signal.signal(signal.SIGINT, runner.stop)
        signal.signal(signal.SIGTERM, runner.stop)
    try:
        runner.start()
        runner.loop()
    finally:
        runner.shutdown()
    return 0
