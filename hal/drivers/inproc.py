"""The in-process backend: a PC-side Link whose other end is an EmulatedDSP, no bus at all.

Time is simulated and owned by the caller: every ``poll()`` advances the DSP by exactly one
control period (one ``EmulatedDSP.tick()``) and returns what it sent in that period. Since
``Rig.read()`` polls once per cycle, one loop cycle is one DSP period; a command sent by
``Rig.write()`` reaches the DSP at once and is applied in the next period, the one-period
delay of a real rig. ``clock()`` is the DSP's simulated time, which the Rig takes as its
clock, so time-outs and heartbeats run in simulated time too: 1000 cycles take
milliseconds and never wait on a wall clock.

Messages cross as the same objects, without a wire codec (``Passthrough``); direction
checks, statistics and the lifecycle are the shared ones of hal.link.Link.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from typing import Any

from hal.config import RigConfig
from hal.link import Link, Role
from hal.messages import Message
from hal.sim.dsp import EmulatedDSP
from pneuservo.config.schema import Config


class Passthrough:
    """The identity codec: an in-process link carries messages, not bytes."""

    def __init__(self) -> None:
        self.stats: dict[str, int] = {}

    def encode(self, msg: Message) -> Message:
        return msg

    def receive(self, unit: Message) -> list[Message]:
        return [unit]


class InprocLink(Link):
    """A 'pc' link to an EmulatedDSP stepped one period per ``poll()`` (see the module doc)."""

    seq_modulo = 0  # sample numbers cross unbounded

    def __init__(self, dsp: EmulatedDSP, role: Role = "pc") -> None:
        if role != "pc":
            raise ValueError("the in-process link is the PC's end; its DSP end is the EmulatedDSP itself")
        super().__init__(Passthrough(), role)
        self.dsp = dsp
        self._inbox: deque[Message] = deque()

    @classmethod
    def from_config(cls, rig_cfg: RigConfig, role: Role = "pc", cfg: Config | None = None,
                    seed: int | None = None) -> "InprocLink":
        """The registry's constructor. The plant comes from ``cfg.simulator`` when the whole
        config is given, else from the defaults; the rig section is always ``rig_cfg``."""
        if cfg is None:
            from pneuservo.config.loader import load

            cfg = load()
        if cfg.rig != rig_cfg:
            cfg = dataclasses.replace(cfg, rig=rig_cfg)
        return cls(EmulatedDSP(cfg, seed=seed), role)

    def clock(self) -> float:
        """The simulated time [s]: the DSP's."""
        return self.dsp.t

    def poll(self, max_msgs: int = 64, reads: int | None = None) -> list[Message]:
        if not self.closed:
            self._inbox.extend(self.dsp.tick())
        return super().poll(max_msgs, reads)

    def _send_raw(self, unit: Any) -> None:
        self.dsp.on_message(unit)

    def _recv_raw(self) -> Any | None:
        return self._inbox.popleft() if self._inbox else None

    def _close(self) -> None:
        self._inbox.clear()


def open_inproc(cfg: Config, role: Role = "pc", seed: int | None = None) -> InprocLink:
    """A PC-side link to a fresh EmulatedDSP on ``cfg`` (plant from cfg.simulator, rig from cfg.rig).

    Prefer this to ``open_link(cfg.rig)``, which only sees the rig section and so builds the
    plant from the default simulator config."""
    return InprocLink(EmulatedDSP(cfg, seed=seed), role)
