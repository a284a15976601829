"""The service process: the command socket, reload, the telemetry writer, the logs.

It runs beside the loop (spawned by it, see pneuservo.daemon.loop) and does everything that
may block or allocate, so the loop never has to. One thread, one selector:

- a Unix stream socket (path, mode and group from the 'daemon' section; mode 0660 by
  default, so only the service's group can command), bound under a umask so it never
  exists with wider permissions; a stale socket file is replaced, a live one refuses the
  start (another daemon is listening);
- line-delimited JSON requests (commands.parse_request), validated here: the loop only ever
  sees typed Commands. Replies go back by the client's id; a loop that does not answer
  within daemon.reply_timeout gets the client a timeout error. 'status' is built here
  (pneuservo.daemon.status) from the loop's latest raw snapshot and the percentiles of its
  shared-memory LoopStats, 'record' and 'reload' here, so replies to pipelined
  requests can come out of order: a client matches them by id;
- reload (the 'reload' command, SIGHUP to this process, or the loop's forwarded SIGHUP):
  the file is loaded and validated whole; an invalid one is refused with its one-line
  reason and nothing changes, a valid one goes to the loop as Command('reload', {'config'});
- the telemetry Writer drains the shared-memory ring into .npy recordings;
- the loop's events are logged through pneuservo.logs, and every STATS_PERIOD the loop's
  statistics (``loop_stats``), read from the shared LoopStats.

It exits when the loop side closes (EOF on the pipes), after draining the ring into the
recording and answering what is still pending.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import signal
import time
from pathlib import Path
from typing import Any

from pneuservo.config.schema import Config
from pneuservo.config.typed import to_dict
from pneuservo.daemon.commands import Command, RequestError, format_reply, parse_request
from pneuservo.daemon.dispatch import LoopQueue
from pneuservo.daemon.faultlog import FILE as FAULTS_FILE
from pneuservo.daemon.faultlog import FaultLog, state_directory
from pneuservo.daemon import status
from pneuservo.daemon.ipc import LoopEnd, ServiceEnd, ServiceError
from pneuservo.daemon.server import RESERVED_COMMANDS, STOP_COMMANDS, Client, SocketServer, bind_socket
from pneuservo.errors import ConfigError

TERM_GRACE = 10.0  # s: after SIGTERM, how long the service waits for the loop to close it
STATS_PERIOD = 10.0  # s: the loop_stats log event

# What a reload applies: the drive's gains, limits and settings (Drive.apply_config) and the
# service's recorder; the rest (the rig, realtime, the estimator, the axis, the loop's period,
# the running law) is the loop's as it started.
RELOADED = ("controller", "safety", "drive", "telemetry")


def ignored_changes(old: Any, new: Any) -> list[str]:
    """The dotted keys a reload from ``old`` to ``new`` changes but does not apply."""

    def changes(path: str, x: Any, y: Any) -> list[str]:
        if isinstance(x, dict) and isinstance(y, dict):
            return [k for name in x.keys() | y.keys() for k in changes(f"{path}.{name}", x.get(name), y.get(name))]
        return [path] if x != y else []

    a, b = to_dict(old), to_dict(new)
    a["controller"] = {"kind": a["controller"]["kind"]}  # the running law stays; its gains reload
    b["controller"] = {"kind": b["controller"]["kind"]}
    keys = [k for section in a if section == "controller" or section not in RELOADED
            for k in changes(section, a[section], b[section])]
    return sorted(k for k in keys if k != "daemon.socket")  # the socket is the command line's


class Service(SocketServer):
    """The service's state; ``run()`` serves until the loop side closes."""

    def __init__(self, end: ServiceEnd, cfg: Config, config_path: str | None = None,
                 overrides: tuple[str, ...] = (), record: str | None = None) -> None:
        from pneuservo import logs

        super().__init__(cfg.daemon)
        self.end, self.cfg, self.config_path, self.overrides = end, cfg, config_path, tuple(overrides)
        self.log = logs.get_logger("service")
        self.loopq = LoopQueue(end, self.dcfg.reply_timeout, self.answer)  # commands to the loop
        self.writer: Any = None
        self.reload_flag = False
        self.term_at = 0.0
        self.record_at_start = record
        self.token_file: Path | None = None  # pneuservo.view.token: the browser's command token
        self.faultlog = FaultLog(state_directory(self.dcfg) / FAULTS_FILE)
        self.token = ""
        self.stats_at = time.monotonic() + STATS_PERIOD

    # --- requests -----------------------------------------------------------------------

    def on_line(self, client: Client, line: bytes) -> None:
        try:
            req_id, cmd = parse_request(line, self.dcfg.max_line, self.cfg)
        except RequestError as exc:
            client.send(format_reply(exc.req_id, False, error=str(exc)))
            return
        if client.stop_only and cmd.name not in RESERVED_COMMANDS:
            client.send(format_reply(req_id, False, error=f"{cmd.name}: too many clients ({self.dcfg.max_clients}): "
                                                          f"this reserved connection may only disable, quick-stop or ask the status"))
            return
        if cmd.name == "status":
            self.reply_status(client, req_id)
        elif cmd.name == "record":
            ok, result = self.record(cmd.args["action"], cmd.args["path"], from_client=True)
            client.send(format_reply(req_id, ok, result if ok else None, "" if ok else result))
        elif cmd.name == "reload":
            self.reload(client, req_id)
        else:
            self.forward(client, req_id, cmd)

    def forward(self, client: Client | None, client_id: Any, cmd: Command) -> None:
        """To the loop, through the queue that keeps a stop ahead of any flood (dispatch.py)."""
        if self.term_at and cmd.name not in STOP_COMMANDS:
            self.answer(client, client_id, False, error=f"{cmd.name}: the daemon is stopping")
            return
        self.loopq.submit(client, client_id, cmd)

    def answer(self, client: Client | None, client_id: Any, ok: bool, result: Any = None,
               error: str = "") -> None:
        if client is not None:
            client.send(format_reply(client_id, ok, result, error))
        elif not ok:
            self.log.error("reload_refused", error=error)

    def on_reply(self, iid: Any, ok: bool, result: Any, error: str) -> None:
        p, late = self.loopq.take(iid)
        if late:
            self.log.warning("late_reply", id=iid, cmd=getattr(p, "cmd", Command("?")).name, ok=ok, error=error)
            if p is None:
                return
        if ok and p.cmd.name == "reload":
            self.cfg = p.cmd.args["config"]
            self.log.info("reloaded", file=str(self.config_path or "default"))
        elif ok and p.cmd.name == "gains":  # the next partial gains merge over these
            controller = dataclasses.replace(self.cfg.controller, **{p.cmd.args["kind"]: p.cmd.args["gains"]})
            self.cfg = dataclasses.replace(self.cfg, controller=controller)
            if isinstance(result, dict) and result.get("unstable"):
                self.log.warning("gains_forced", kind=p.cmd.args["kind"], reason=result["unstable"])
        elif ok and p.cmd.name == "faults" and isinstance(result, dict):
            result = {**result, "earlier": self.faultlog.earlier()}  # from the runs before a restart
        if not late:
            self.answer(p.client, p.client_id, ok, result, error)
        self.loopq.send()

    def reply_status(self, client: Client, req_id: Any) -> None:
        st = self.end.last_status
        if st is None:
            client.send(format_reply(req_id, False, error="status: the loop has not published a status yet"))
            return
        if isinstance(st, tuple):  # the loop's raw snapshot (a dict: a test's own status)
            st = status.build(st, self.end.stats)
        extra = {"age": time.monotonic() - self.end.status_time,
                 "service": {"clients": len(self.clients), "pending": len(self.loopq.pending),
                             "queued": len(self.loopq.queue),
                             "connections": {"reserved_open": self.reserved_open(), **self.counters},
                             "fault_history": self.faultlog.summary(),
                             "recording": str(self.writer.path) if self.writer is not None else None,
                 "telemetry": self.end.ring_name, "token_file": str(self.token_file or "")}}
        client.send(format_reply(req_id, True, {**st, **extra}))

    # --- reload and recording -----------------------------------------------------------

    def reload(self, client: Client | None, client_id: Any = None) -> None:
        from pneuservo.config.loader import load

        try:
            new = load(self.config_path, self.overrides)
        except ConfigError as exc:
            self.answer(client, client_id, False, error=f"reload: refused, nothing changed: {exc}")
            return
        changed = ignored_changes(self.cfg, new)
        if changed:
            self.log.warning("reload_ignored", keys=changed, reason="applies at the next start")
        new = dataclasses.replace(new, daemon=self.cfg.daemon)
        self.log.info("reload", file=str(self.config_path or "default"))
        self.warn_changes(self.cfg, new)
        self.forward(client, client_id, Command("reload", {"config": new}))

    def warn_changes(self, old: Any, new: Any) -> None:
        """A reload that changes a safety limit or the output limits, or brings forced unstable
        gains, is logged at warning: the drive is about to run with other protections."""
        from pneuservo.config.typed import to_dict
        from pneuservo.model import unstable

        for section, a, b in (("safety", old.safety, new.safety), ("controller.limits", old.controller.limits,
                                                                   new.controller.limits)):
            da, db = to_dict(a), to_dict(b)
            changes = {k: [da[k], db[k]] for k in da if da[k] != db[k]}
            if changes:
                self.log.warning("reload_limits_changed", section=section, changes=changes)
        for kind in ("dsc", "mdsc"):
            why = unstable(kind, new.controller.gains(kind), new.loop.period)
            if why:
                self.log.warning("reload_gains_forced", kind=kind, reason=why)

    def record(self, action: str, path: str | None, from_client: bool = False) -> tuple[bool, Any]:
        """Start or stop the Writer; (True, result) or (False, one-line reason)."""
        from pneuservo.daemon import telemetry

        tcfg = self.cfg.telemetry
        if action == "stop":
            if self.writer is None:
                return False, "record: not recording"
            w, self.writer = self.writer, None
            try:
                w.close()
            except OSError as exc:
                return False, f"record: {w.path}: {exc.strerror or exc}"
            result = {"path": str(w.path), "paths": [str(p) for p in w.paths], "records": w.records,
                      "lost": w.lost}
            self.log.info("record_stop", **result)
            return True, result
        if self.writer is not None:
            return False, f"record: already recording to {self.writer.path}"
        # One rule for `run --record` and a client's `record start` (telemetry.recording_target):
        # anyone in the socket's group may record, so no path leaves telemetry.directory.
        try:
            target, create = telemetry.recording_target(tcfg.directory, path,
                                                        time.strftime("run-%Y%m%d-%H%M%S.npy"))
        except ValueError as exc:
            return False, f"record: {exc}"
        if create:
            self.log.info("record_directory_created", directory=tcfg.directory)
        try:
            ring = self.end.telemetry
            if ring is None:
                return False, "record: this daemon has no telemetry ring"
            # From start-up (--record), keep every cycle still in the ring, not just those from now.
            cursor = None if from_client else ring.oldest()
            self.writer = telemetry.Writer(target, ring, cursor=cursor, rotate_bytes=tcfg.rotate_bytes,
                                           rotate_seconds=tcfg.rotate_seconds,
                                           flush_interval=tcfg.flush_interval, fsync=tcfg.fsync)
        except (OSError, telemetry.TelemetryError) as exc:
            return False, f"record: cannot record to {target}: {getattr(exc, 'strerror', None) or exc}"
        self.log.info("record_start", path=str(self.writer.path))
        return True, {"path": str(self.writer.path), "recording": True, "created": tcfg.directory if create else None}

    def drain(self) -> None:
        try:
            self.writer.poll()
        except OSError as exc:  # e.g. a full disk: the recording ends, the daemon goes on
            self.log.error("record_failed", path=str(self.writer.path), error=exc.strerror or str(exc))
            self.writer = None

    # --- messages from the loop ---------------------------------------------------------

    def on_loop(self, msgs: list[tuple]) -> None:
        for m in msgs:
            if m[0] == "reply":
                self.on_reply(*m[1:])
            elif m[0] == "event" and m[1] == "fault":
                self.on_fault(m[3], m[2])
            elif m[0] == "event":
                self.log_event(m[1], m[3])
            elif m[0] == "reload":
                self.reload(None)

    def on_fault(self, fields: dict, wall: float) -> None:
        """A new fault from the loop: logged with everything it has (error level; a
        warning-level fault at warning) and added to the persisted history."""
        rec = self.faultlog.add(fields.get("record") or {}, wall)
        kv = {k: rec[k] for k in ("code", "name", "message", "value", "t")}
        (self.log.warning if rec.get("level") == "warning" else self.log.error)("fault", fault_level=rec["level"], **kv)

    def log_event(self, name: str, fields: dict) -> None:
        reserved = {"event", "level", "logger", "timestamp"}
        kv = {(f"{k}_" if k in reserved else str(k)): v for k, v in fields.items()}
        level = str(fields.get("level", ""))
        if level == "disable" or name.endswith(("_error", "_failed")):
            self.log.error(name, **kv)
        elif level in ("stop", "warning") or "fault" in name or name.endswith("_refused"):
            self.log.warning(name, **kv)
        else:
            self.log.info(name, **kv)

    def log_stats(self) -> None:
        stats = self.end.stats
        if stats is not None and stats.cycles:
            st = self.end.last_status  # the bus refusals by reason, from the loop's latest snapshot
            refused = status.build(st)["rig"]["refused"] if isinstance(st, tuple) else None
            self.log.info("loop_stats", **stats.summary(), refused=refused)

    def write_token(self) -> None:
        """The browser view's command token (pneuservo.view.token), new at each start."""
        from pneuservo.view.token import token_path, write_token

        self.token_file = token_path(self.dcfg, self.path)
        try:
            self.token = write_token(self.token_file, self.dcfg.group)
        except (OSError, KeyError) as exc:
            self.close()
            raise ServiceError(f"cannot write the command token {self.token_file}: {exc}") from None

    # --- the selector loop --------------------------------------------------------------

    def on_signal(self, signum: int) -> None:
        if signum == signal.SIGHUP:
            self.reload_flag = True
        elif signum == signal.SIGTERM and not self.term_at:
            # the loop stops us by closing the pipes; SIGTERM (systemd's to the whole group)
            # only bounds the wait for that
            self.term_at = time.monotonic() + TERM_GRACE

    def run(self) -> int:
        if self.record_at_start or self.cfg.telemetry.enabled:
            ok, result = self.record("start", self.record_at_start)
            if not ok:
                self.log.error("record_failed", error=result)
        while True:
            now = time.monotonic()
            timeout = 0.05 if (self.writer is not None or self.end.pending) else 0.5
            first = self.loopq.next_deadline()
            if first is not None:
                timeout = max(0.0, min(timeout, first - now))
            self.serve(timeout, self.end.read_fds())
            self.end.flush()
            self.on_loop(self.end.receive())
            if self.reload_flag:
                self.reload_flag = False
                self.reload(None)
            self.loopq.expire(time.monotonic())
            self.save_faults(time.monotonic())
            if time.monotonic() >= self.stats_at:
                self.stats_at += STATS_PERIOD
                self.log_stats()
            if self.writer is not None:
                self.drain()
            if self.end.closed or (self.term_at and time.monotonic() > self.term_at):
                return self.finish()

    def save_faults(self, now: float, force: bool = False) -> None:
        was, why = self.faultlog.error, self.faultlog.flush(now, force)
        if why and why != was:  # once per cause, not once a second
            self.log.error("fault_history_failed", error=why)

    def finish(self) -> int:
        self.on_loop(self.end.receive())
        self.save_faults(time.monotonic(), force=True)
        self.loopq.flush_queue("the loop stopped")
        for iid in list(self.loopq.pending):
            self.on_reply(iid, False, None, f"{self.loopq.pending[iid].cmd.name}: the loop stopped")
        if self.writer is not None:
            self.record("stop", None)
        if self.token_file is not None:
            from pneuservo.view.token import remove_token

            remove_token(self.token_file, self.token)
        self.close()
        self.end.close()
        self.log.info("service_stopped")
        return 0


def spawn(loop_end: LoopEnd, service_end: ServiceEnd, cfg: Config, config_path: str | None = None,
          overrides: tuple[str, ...] = (), record: str | None = None,
          timeout: float = 30.0) -> multiprocessing.process.BaseProcess:
    """Start the service process (spawn context), close this process's copies of its pipe
    ends (so each side sees EOF when the other exits) and wait for it to listen. Raises
    ServiceError, with the service's reason, if it could not (the process is reaped)."""
    proc = multiprocessing.get_context("spawn").Process(
        target=main, name="pneuservo-service", args=(service_end, cfg),
        kwargs={"config_path": config_path, "overrides": tuple(overrides), "record": record})
    proc.start()
    service_end.close()
    try:
        loop_end.wait_service(timeout)
    except ServiceError:
        proc.join(2.0)
        if proc.is_alive():
            proc.kill()
            proc.join()
        raise
    return proc


def _ignore_inherited_signals() -> None:
    # Ctrl-C reaches the whole process group: the loop handles it and then closes us.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def main(end: ServiceEnd, cfg: Config, config_path: str | None = None, overrides: tuple[str, ...] = (),
         record: str | None = None) -> int:
    """The service process's entry point (a multiprocessing 'spawn' target)."""
    from pneuservo import logs

    _ignore_inherited_signals()
    logs.configure()
    log = logs.get_logger("service")
    try:
        service = Service(end, cfg, config_path, overrides, record)
        service.listen(*bind_socket(cfg.daemon, lambda msg: log.warning("socket_squatted", detail=msg)))
        service.write_token()
    except ServiceError as exc:
        log.error("service_failed", error=str(exc))
        end.hello(False, str(exc))
        end.flush()
        end.close()
        return 1
    why = service.faultlog.load()
    if why:
        log.warning("fault_history_unreadable", error=why)
    end.hello(True, str(service.path))
    log.info("listening", socket=str(service.path), mode=f"{cfg.daemon.mode:#o}", pid=os.getpid())
    try:
        return service.run()
    except Exception:  # a bug here must leave a trace in the journal, and free the socket
        log.exception("service_crashed")
        service.close()
        return 1
