"""A validating relay: every valid frame on ``--opt input=KEY`` is republished unchanged on
``--opt output=KEY``; invalid ones are rejected and counted. The smallest real service, used by
the runtime's integration tests and handy for bridging a key to another robot namespace.

Options: ``input`` (key, default ``tta/<robot>/relay/in``), ``output`` (default
``tta/<robot>/relay/out``), ``mode`` (``fifo``/``latest``), ``depth``, ``work_ms`` (simulated
processing time, for back-pressure tests).
"""
from __future__ import annotations

import time

from common.codec import encode
from common.config import TtaConfig
from common.frames import Frame
from common.service import Input, Output, Service


class Relay(Service):
    name = "relay"

    def __init__(self, cfg: TtaConfig, options: dict | None = None):
        super().__init__(cfg, options)
        o = self.options
        self.inputs = {"in": Input(key=o.get("input", f"{self.keys.root}/relay/in"), mode=o.get("mode", "fifo"),
                                   depth=int(o.get("depth", 64)))}
        self.outputs = {"out": Output(key=o.get("output", f"{self.keys.root}/relay/out"), block=True)}
        self.work_s = float(o.get("work_ms", 0)) / 1e3

    def on_frame(self, input_name: str, frame: Frame) -> None:
        if self.work_s:
            time.sleep(self.work_s)
        self.publish("out", encode(frame))


def make_service(cfg: TtaConfig, options: dict | None = None) -> Relay:
    return Relay(cfg, options)
