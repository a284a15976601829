"""Loop <-> service channels: commands down, replies, events and status up, telemetry in shm.

Three anonymous pipes carry length-prefixed pickles: ``cmd`` (service -> loop), ``rep``
(loop -> service: replies) and ``evt`` (loop -> service: events, reload requests).
Replies have their own pipe so that a flood of events can never crowd out an answer. The
loop's ends are O_NONBLOCK: a message that does not fit waits in a small bounded buffer
that the next call flushes, and when that buffer is full the message is dropped and
counted; the loop never waits on the service. Pickles are safe here: both ends are this
program (the service is the loop's own child), nothing from a socket is ever unpickled.

The status and the loop's statistics live in shared memory, not in a pipe: the loop
publishes its raw status snapshot in a pneuservo.daemon.status.Slot (``LoopEnd.status``;
the service reads the latest, ``ServiceEnd.last_status``) and records into a shared LoopStats
(``LoopEnd.stats``, attached read-only as ``ServiceEnd.stats``), from which the service
computes the percentiles.

``make_channels()`` runs in the loop process before the service is spawned; the ServiceEnd
pickles into the spawned child (its fds are passed with multiprocessing's DupFd), and the
parent then closes its copies (``ServiceEnd.close()``, done by service.spawn), so
each side sees EOF when the other exits.
"""

from __future__ import annotations

import fcntl
import os
import pickle
import select
import struct
import time
from typing import Any

from pneuservo.errors import PneuservoError

HEADER = struct.Struct("<I")
MAX_FRAME = 16 << 20  # bytes: a length beyond this is a corrupt stream, not a message
PIPE_SIZE = 1 << 20  # asked of the kernel (F_SETPIPE_SZ); the default 64 KiB if refused
F_SETPIPE_SZ = 1031  # Linux fcntl
LOOP_PENDING = 256 << 10  # bytes the loop may hold back per pipe before it drops
# bytes of commands the loop reads in one cycle: a profile's megabytes come over several
# (100k rows: 4 MB in 16 cycles), never all in one
LOOP_READ = 256 << 10
SERVICE_PENDING = 8 << 20  # bytes of commands the service may queue for a busy loop (a 100k-row profile: 4 MB)
HELLO = -1  # request id of the service's start-up report (never a client's: those are >= 1)


class ServiceError(PneuservoError):
    """The service process could not start (e.g. another daemon holds the socket)."""


def _frame(obj: Any) -> bytes:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    return HEADER.pack(len(data)) + data


def _set_nonblocking(fd: int) -> None:
    os.set_blocking(fd, False)


def _enlarge(fd: int) -> None:
    try:
        fcntl.fcntl(fd, F_SETPIPE_SZ, PIPE_SIZE)
    except OSError:
        pass  # unprivileged and above /proc/sys/fs/pipe-max-size: the default size will do


def _pipe() -> tuple[int, int]:
    r, w = os.pipe()
    _enlarge(w)
    return r, w


class _Sender:
    """One pipe's write end: never blocks, holds back at most ``cap`` bytes, drops beyond."""

    def __init__(self, fd: int, cap: int) -> None:
        self.fd = fd
        self.cap = cap
        self.buf = bytearray()
        self.closed = False
        _set_nonblocking(fd)

    def send(self, obj: Any) -> bool:
        """Queue and try to write one message; False if it was dropped."""
        if self.closed:
            return False
        frame = _frame(obj)
        if len(self.buf) + len(frame) > self.cap:
            return False
        self.buf += frame
        return self.flush()

    def flush(self) -> bool:
        """Write what the pipe takes now; False once the reader is gone (EPIPE)."""
        if not self.buf or self.closed:
            return not self.closed
        try:
            n = os.write(self.fd, self.buf)
        except BlockingIOError:
            return True
        except OSError:  # EPIPE: the reader is gone, and what was held back with it
            self.closed = True
            self.buf.clear()
            return False
        del self.buf[:n]
        return True

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
        self.closed = True


class _Receiver:
    """One pipe's read end: reassembles frames from non-blocking reads; junk is counted."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.buf = bytearray()
        self.bad = 0
        self.eof = False
        _set_nonblocking(fd)

    def fill(self, max_bytes: int = 1 << 30) -> None:
        """Read what the pipe holds, at most about ``max_bytes``, and append it to the buffer
        once (64 KiB appends to a growing buffer cost a 4 MB profile 5 ms of reallocation)."""
        if self.eof or self.fd < 0:
            return
        chunks = []
        for _ in range(max(1, max_bytes >> 16)):
            try:
                chunk = os.read(self.fd, 1 << 16)
            except BlockingIOError:
                break
            except OSError:
                self.eof = True
                break
            if not chunk:
                self.eof = True
                break
            chunks.append(chunk)
            if len(chunk) < 1 << 16:
                break
        if chunks:
            self.buf += b"".join(chunks)  # one chunk: joined without a copy

    def complete(self) -> bool:
        """A whole frame is buffered."""
        buf = self.buf
        return len(buf) >= HEADER.size and len(buf) >= HEADER.size + HEADER.unpack_from(buf)[0]

    def frames(self, out: list, max_n: int = 1 << 30) -> None:
        """Append up to ``max_n`` decoded messages to ``out``."""
        buf = self.buf
        while len(out) < max_n and len(buf) >= HEADER.size:
            (n,) = HEADER.unpack_from(buf)
            if n > MAX_FRAME:  # no way to find the next frame: discard what is buffered
                self.bad += 1
                buf.clear()
                return
            end = HEADER.size + n
            if len(buf) < end:
                return
            try:  # from the buffer itself: a profile's megabytes are not copied twice first
                with memoryview(buf) as view, view[HEADER.size:end] as data:
                    out.append(pickle.loads(data))  # noqa: S301 - our own process's pickles
            except Exception:  # junk must never stop the reader
                self.bad += 1
            del buf[:end]

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
        self.eof = True


class LoopEnd:
    """The loop process's side. Every method is non-blocking and cheap when idle."""

    def __init__(self, cmd_r: int, rep_w: int, evt_w: int, telemetry: Any = None, stats: Any = None,
                 slot: Any = None) -> None:
        self._cmd = _Receiver(cmd_r)
        self._rep = _Sender(rep_w, LOOP_PENDING)
        self._evt = _Sender(evt_w, LOOP_PENDING)
        self._poll = select.poll()
        self._poll.register(cmd_r, select.POLLIN)
        self.telemetry = telemetry  # telemetry.Ring (writer side) or None
        self.stats = stats  # a shared LoopStats (the creator's side) or None
        self.slot = slot  # the status Slot (writer)
        self._snapshot: Any = None  # its pneuservo.daemon.status.Snapshot, made at the first status
        self.bad_commands = 0
        self.service: tuple[str, str] | None = None  # ("ready", socket path) or ("failed", reason)
        self.dropped_status = 0
        self.dropped_events = 0
        self.dropped_replies = 0

    @property
    def peer_closed(self) -> bool:
        """The service has gone (EOF on the command pipe, or a broken reply pipe)."""
        return self._cmd.eof or self._rep.closed

    def counters(self) -> dict[str, int]:
        return {"dropped_replies": self.dropped_replies, "dropped_events": self.dropped_events,
                "dropped_status": self.dropped_status, "bad_commands": self.bad_commands + self._cmd.bad}

    def poll_commands(self, max_n: int = 4) -> list[tuple[int, Any]]:
        """Up to ``max_n`` (req_id, Command) waiting from the service; [] at once if none."""
        if self._rep.buf:
            self._rep.flush()
        if self._evt.buf:
            self._evt.flush()
        if not self._cmd.complete():
            if self._cmd.eof or not self._poll.poll(0):
                return []
            self._cmd.fill(LOOP_READ)
        out: list = []
        self._cmd.frames(out, max_n)
        good = []
        for m in out:
            if isinstance(m, tuple) and len(m) == 2 and type(m[0]) is int:
                if m[0] == HELLO and isinstance(m[1], tuple):
                    self.service = m[1]
                    continue
                if hasattr(m[1], "name") and hasattr(m[1], "args"):
                    good.append(m)
                    continue
            self.bad_commands += 1
        return good

    def wait_service(self, timeout: float = 30.0) -> str:
        """Block (at start-up only) until the service reports; its socket path, or ServiceError.
        The report is the first frame the service sends, before any command."""
        deadline = time.monotonic() + timeout
        while self.service is None:
            out: list = []
            self._cmd.frames(out, 1)
            if out:
                m = out[0]
                if isinstance(m, tuple) and len(m) == 2 and m[0] == HELLO and isinstance(m[1], tuple):
                    self.service = m[1]
                    break
                self._cmd.buf[:0] = _frame(m)  # not the report: leave it for poll_commands
                raise ServiceError("the service sent a command before its start-up report")
            left = deadline - time.monotonic()
            if left <= 0 or self._cmd.eof:
                raise ServiceError("the service process exited before it reported" if self._cmd.eof
                                   else f"the service process did not report within {timeout:g} s")
            select.select([self._cmd.fd], [], [], left)
            self._cmd.fill()
        state, detail = self.service
        if state != "ready":
            raise ServiceError(f"service: {detail}")
        return detail

    def reply(self, req_id: int, ok: bool, result: dict | None = None, error: str = "") -> None:
        if not self._rep.send((req_id, bool(ok), result, str(error))):
            self.dropped_replies += 1

    def event(self, name: str, **fields: Any) -> None:
        if not self._evt.send(("event", name, time.time(), fields)):
            self.dropped_events += 1

    def status(self, snap: Any) -> None:
        """Publish any picklable object as the status (tests; the loop publishes ``status_of_drive``
        and ``status_of_rig``)."""
        if not self.slot.publish(snap, time.monotonic()):
            self.dropped_status += 1

    def status_of_drive(self, drive: Any) -> None:
        """The drive's half of the status snapshot (pneuservo.daemon.status.Snapshot), kept
        for ``status_of_rig``, which publishes both."""
        if self._snapshot is None:
            from pneuservo.daemon.status import Snapshot

            self._snapshot = Snapshot(self.slot)
        self._snapshot.take_drive(drive)

    def status_of_rig(self, rig: Any) -> None:
        """Publish the snapshot: the drive's half taken last and the rig's now."""
        if self._snapshot is not None and not self._snapshot.publish_rig(rig, time.monotonic()):
            self.dropped_status += 1

    def request_reload(self) -> None:
        """What the loop's SIGHUP flag turns into: the service reloads the config file."""
        self._evt.send(("reload",))

    def close(self) -> None:
        """Close the pipes (the service sees EOF, drains and exits) and the telemetry ring.
        An unlinked ring stays mapped in the service until it has drained it."""
        self._rep.flush()
        self._evt.flush()
        for end in (self._cmd, self._rep, self._evt):
            end.close()
        ring, self.telemetry = self.telemetry, None
        if ring is not None:
            ring.close()
            getattr(ring, "unlink", lambda: None)()
        if self.stats is not None:
            self.stats.close()  # unlinked; the service's read-only mapping stays until it exits
        if self.slot is not None:
            self.slot.close()
            self.slot = None

    def __enter__(self) -> "LoopEnd":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _rebuild_service_end(cmd_w: Any, rep_r: Any, evt_r: Any, ring_name: str | None,
                         stats_name: str | None, slot_name: str) -> "ServiceEnd":
    end = ServiceEnd(cmd_w.detach(), rep_r.detach(), evt_r.detach(), ring_name, stats_name, slot_name)
    end.attach()  # now, while the loop waits for the service's report: it unlinks them when it stops
    return end


class ServiceEnd:
    """The service process's side: reads everything the loop sends, queues commands.

    Messages from ``receive()``/``wait()``: ("reply", req_id, ok, result, error),
    ("event", name, wall_time, fields), ("reload",). The latest status is ``last_status``
    (published at ``status_time``, monotonic), read from the status Slot."""

    def __init__(self, cmd_w: int, rep_r: int, evt_r: int, ring_name: str | None = None,
                 stats_name: str | None = None, slot_name: str = "") -> None:
        self._cmd = _Sender(cmd_w, SERVICE_PENDING)
        self._rep = _Receiver(rep_r)
        self._evt = _Receiver(evt_r)
        self.ring_name = ring_name
        self._ring: Any = None
        self.stats_name = stats_name
        self._stats: Any = None
        self.slot_name = slot_name
        self._slot: Any = None

    def __reduce__(self) -> tuple:
        from multiprocessing.reduction import DupFd

        return _rebuild_service_end, (DupFd(self._cmd.fd), DupFd(self._rep.fd), DupFd(self._evt.fd),
                                      self.ring_name, self.stats_name, self.slot_name)

    @property
    def telemetry(self) -> Any:
        """The telemetry ring, attached (reader side) on first use; None if there is none."""
        if self._ring is None and self.ring_name:
            from pneuservo.daemon.telemetry import Ring

            self._ring = Ring.attach(self.ring_name)
        return self._ring

    @property
    def stats(self) -> Any:
        """The loop's LoopStats, attached read-only on first use; None if it has none."""
        if self._stats is None and self.stats_name:
            from pneuservo.daemon.stats import LoopStats

            self._stats = LoopStats.attach(self.stats_name)
        return self._stats

    def attach(self) -> None:
        """Map the loop's shared status slot and statistics (the service does at start-up)."""
        from pneuservo.daemon.status import Slot

        if self._slot is None and self.slot_name:
            self._slot = Slot.attach(self.slot_name)
        self.stats  # noqa: B018 - attaches

    def _status(self) -> tuple[Any, float] | None:
        if self._slot is None:
            self.attach()
        return self._slot.read() if self._slot is not None else None

    @property
    def last_status(self) -> Any:
        """The loop's latest status snapshot, or None before the first."""
        st = self._status()
        return None if st is None else st[0]

    @property
    def status_time(self) -> float:
        """When the latest status was published (CLOCK_MONOTONIC, s); 0 before the first."""
        st = self._status()
        return 0.0 if st is None else st[1]

    @property
    def closed(self) -> bool:
        """The loop side has closed (or died): nothing more will come."""
        return self._rep.eof and self._evt.eof and not self._rep.buf and not self._evt.buf

    def read_fds(self) -> list[int]:
        return [r.fd for r in (self._rep, self._evt) if not r.eof and r.fd >= 0]

    @property
    def cmd_fd(self) -> int:
        return self._cmd.fd

    @property
    def pending(self) -> bool:
        """Commands are held back waiting for the pipe: select cmd_fd for writing."""
        return bool(self._cmd.buf) and not self._cmd.closed

    def send_command(self, req_id: int, cmd: Any) -> bool:
        """Queue one command for the loop; False if the loop is gone or too far behind."""
        return self._cmd.send((req_id, cmd))

    def flush(self) -> None:
        self._cmd.flush()

    def hello(self, ok: bool, detail: str) -> None:
        """Report the start-up to the loop: ok with the socket path, or the reason it failed."""
        self._cmd.send((HELLO, ("ready" if ok else "failed", detail)))

    @property
    def bad_messages(self) -> int:
        return self._rep.bad + self._evt.bad

    def receive(self) -> list[tuple]:
        """Everything that has arrived, without blocking."""
        out: list = []
        self._rep.fill()
        replies: list = []
        self._rep.frames(replies)
        for m in replies:
            if isinstance(m, tuple) and len(m) == 4:
                out.append(("reply", *m))
            else:
                self._rep.bad += 1
        self._evt.fill()
        events: list = []
        self._evt.frames(events)
        for m in events:
            if not isinstance(m, tuple) or not m:
                self._evt.bad += 1
                continue
            if not ((m[0] == "event" and len(m) == 4) or m == ("reload",)):
                self._evt.bad += 1
                continue
            out.append(m)
        return out

    def wait(self, timeout: float | None = None) -> list[tuple]:
        """Block up to ``timeout`` [s] for something from the loop, then receive()."""
        self.flush()
        fds = self.read_fds()
        if fds:
            wfds = [self._cmd.fd] if self.pending else []
            select.select(fds, wfds, [], timeout)
            self.flush()
        return self.receive()

    def close(self) -> None:
        for end in (self._cmd, self._rep, self._evt):
            end.close()
        ring, self._ring = self._ring, None
        if ring is not None:
            ring.close()
        self._stats = None
        slot, self._slot = self._slot, None
        if slot is not None:
            slot.close()

    def __enter__(self) -> "ServiceEnd":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_channels(telemetry: Any = 1 << 15, period: float | None = None) -> tuple[LoopEnd, ServiceEnd]:
    """The pair of ends, in the loop process, before the service is spawned. ``telemetry``
    is the ring's capacity [records] or a Config (its telemetry.ring_capacity, and its
    loop.period for the shared LoopStats); the loop pushes into ``LoopEnd.telemetry`` and
    records into ``LoopEnd.stats``. 0 or None: no ring; no period: no shared stats."""
    capacity = getattr(getattr(telemetry, "telemetry", None), "ring_capacity", telemetry)
    period = period or getattr(getattr(telemetry, "loop", None), "period", None)
    cmd_r, cmd_w = _pipe()
    rep_r, rep_w = _pipe()
    evt_r, evt_w = _pipe()
    ring = None
    if capacity:
        from pneuservo.daemon.telemetry import Ring

        ring = Ring.create(int(capacity))
    stats = None
    if period:
        from pneuservo.daemon.stats import LoopStats

        stats = LoopStats.create(period, shared=True)
    from pneuservo.daemon.status import Slot

    slot = Slot.create()
    loop = LoopEnd(cmd_r, rep_w, evt_w, ring, stats, slot)
    service = ServiceEnd(cmd_w, rep_r, evt_r, getattr(ring, "name", None), getattr(stats, "name", None), slot.name)
    return loop, service
