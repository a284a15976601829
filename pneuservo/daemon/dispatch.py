"""The service's commands to the loop: a queue that no flood can put in front of a stop.

The loop takes MAX_COMMANDS a cycle from its pipe. The service keeps at most MAX_IN_FLIGHT
commands in that pipe and the rest here, in arrival order; ``disable`` and ``quick-stop``
go to the head and into the pipe at once, so a stop waits 2-3 cycles at most behind
whatever a flood of pipelined requests queued. Each request gets its answer, or a time-out
error after daemon.reply_timeout (queued or sent); a late answer of an expired one is still
handed back (``take``), so the service's view of the config stays right.
"""

from __future__ import annotations

import collections
import dataclasses
import time
from typing import Any, Callable

from pneuservo.daemon.commands import Command
from pneuservo.daemon.server import STOP_COMMANDS, Client

MAX_IN_FLIGHT = 8  # commands in the loop's pipe at once: a stop sent now waits at most 2-3 cycles
MAX_WAITING = 32  # requests of one connection waiting for the loop; more are refused
MAX_EXPIRED = 1000  # expired requests remembered for their late answers


@dataclasses.dataclass
class Pending:
    """A command for the loop, waiting for its answer."""

    client: Client | None  # None: the service's own (SIGHUP reload)
    client_id: Any
    cmd: Command
    deadline: float


Answer = Callable[..., None]  # answer(client, client_id, ok, result=None, error="")


class LoopQueue:
    """``submit`` a command, ``take`` its reply, ``expire`` what waited too long."""

    def __init__(self, end: Any, reply_timeout: float, answer: Answer) -> None:
        self.end, self.reply_timeout, self.answer = end, reply_timeout, answer
        self.pending: dict[int, Pending] = {}  # in the loop's pipe, by internal id
        self.queue: collections.deque[Pending] = collections.deque()  # not sent yet
        self.expired: dict[int, Pending] = {}
        self.next_id = 1

    def submit(self, client: Client | None, client_id: Any, cmd: Command) -> None:
        if client is not None and client.waiting >= MAX_WAITING:
            self.answer(client, client_id, False,
                        error=f"{cmd.name}: more than {MAX_WAITING} requests of this connection are waiting")
            return
        p = Pending(client, client_id, cmd, time.monotonic() + self.reply_timeout)
        if client is not None:
            client.waiting += 1
        if cmd.name in STOP_COMMANDS:
            self.queue.appendleft(p)
            self.send(force=1)
        else:
            self.queue.append(p)
            self.send()

    def send(self, force: int = 0) -> None:
        """Move queued commands into the pipe while fewer than MAX_IN_FLIGHT are in it; the
        first ``force`` (a stop at the head) go regardless."""
        while self.queue and (force > 0 or len(self.pending) < MAX_IN_FLIGHT):
            force -= 1
            p = self.queue.popleft()
            iid, self.next_id = self.next_id, self.next_id + 1
            if not self.end.send_command(iid, p.cmd):
                self._done(p, f"{p.cmd.name}: the loop is not taking commands")
                continue
            self.pending[iid] = p

    def take(self, iid: Any) -> tuple[Pending | None, bool]:
        """The request a reply is for, and whether it came late (after its time-out)."""
        p = self.pending.pop(iid, None)
        if p is None:
            return self.expired.pop(iid, None), True
        if p.client is not None:
            p.client.waiting -= 1
        return p, False

    def expire(self, now: float) -> None:
        too_late = f"no answer from the loop within {self.reply_timeout:g} s"
        while self.queue and self.queue[0].deadline <= now and self.queue[0].cmd.name not in STOP_COMMANDS:
            p = self.queue.popleft()  # queued in order: the head is the oldest
            self._done(p, f"{p.cmd.name}: {too_late}")
        for iid in [i for i, p in self.pending.items() if p.deadline <= now]:
            p = self.expired[iid] = self.pending.pop(iid)
            if len(self.expired) > MAX_EXPIRED:  # a loop that never answers: forget the oldest
                del self.expired[next(iter(self.expired))]
            self._done(p, f"{p.cmd.name}: {too_late}")

    def next_deadline(self) -> float | None:
        waiting = (*self.pending.values(), *self.queue)
        return min(p.deadline for p in waiting) if waiting else None

    def flush_queue(self, reason: str) -> None:
        """Answer every request not yet sent with ``reason`` (the loop stopped)."""
        while self.queue:
            p = self.queue.popleft()
            self._done(p, f"{p.cmd.name}: {reason}")

    def _done(self, p: Pending, error: str) -> None:
        if p.client is not None:
            p.client.waiting -= 1
        self.answer(p.client, p.client_id, False, error=error)
