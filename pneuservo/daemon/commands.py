"""The daemon's command set: names, argument schemas, and validation into typed commands.

Shared by the socket server (which validates every request before the loop sees it), the
loop (which gets ``Command`` objects only) and ``pneuservo ctl`` (which builds requests).

A request is one line of JSON: ``{"id": 7, "cmd": "move", "args": {"position": 0.05}}``.
Each command's arguments are a frozen dataclass with ``spec()`` fields, so the config
builder's checks apply unchanged: unknown arguments with a close-match suggestion, missing
ones, wrong types, non-finite numbers, ranges with units. Every refusal is a CommandError
of one line that starts with the command's name.
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import json
import math
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping

from pneuservo import trajectory
from pneuservo.config.schema import CHECKED_LAWS, Config, ControllerConfig, ControllerKind
from pneuservo.config.typed import BuildError, Invalid, build, spec, to_dict
from pneuservo.daemon.reference import Extent
from pneuservo.errors import CommandError

MAX_POSITION = 10.0  # m: no rig is longer; the drive checks the real software end positions
MAX_ID_LEN = 64  # characters of a string request id


@dataclass(frozen=True)
class Command:
    """One validated command: ``args`` hold typed SI values (see COMMANDS for each schema)."""

    name: str
    args: dict = field(default_factory=dict)


class RequestError(CommandError):
    """A refused request; ``req_id`` is the client's id when it could be read (else None)."""

    def __init__(self, message: str, req_id: Any = None) -> None:
        super().__init__(message)
        self.req_id = req_id


# --- argument schemas ------------------------------------------------------------------

@dataclass(frozen=True)
class NoArgs:
    pass


@dataclass(frozen=True)
class MoveArgs:
    """A jerk-limited point-to-point move; omitted limits take the drive's defaults."""

    position: float = spec(ge=0.0, le=MAX_POSITION, unit="m", doc="target, absolute from the chamber-1 end")
    vmax: float | None = spec(None, gt=0, le=100.0, unit="m/s")
    amax: float | None = spec(None, gt=0, le=1e4, unit="m/s^2")
    jmax: float | None = spec(None, gt=0, le=1e7, unit="m/s^3")
    tolerance: float | None = spec(None, gt=0, le=1.0, unit="m", doc="motion-complete band")
    dwell: float | None = spec(None, ge=0, le=3600.0, unit="s", doc="time inside the band")


@dataclass(frozen=True)
class TrajectoryArgs:
    spec: str = spec(doc="'KIND:key=value,...' (pneuservo.trajectory), relative to the current position")


@dataclass(frozen=True)
class ControllerArgs:
    kind: ControllerKind = spec()


@dataclass(frozen=True)
class GainsArgs:
    kind: ControllerKind = spec()
    values: dict = spec(doc="{name: value}, merged over the current gains of that kind")
    force: bool = spec(False, doc="apply gains that break the checkable stability conditions (logged)")


@dataclass(frozen=True)
class RecordArgs:
    action: Literal["start", "stop"] = spec()
    path: str | None = spec(None, doc="file to record to (start); default: the telemetry directory")


@dataclass(frozen=True)
class CommandSpec:
    """A command's schema, where it is served, and its one-line help."""

    args: type
    doc: str
    service: bool = False  # answered by the service process itself (not forwarded as is)


COMMANDS: dict[str, CommandSpec] = {
    "status": CommandSpec(NoArgs, "state, active faults, loop stats, position, reference, controller", True),
    "enable": CommandSpec(NoArgs, "enable the drive (bumpless: the reference starts at the position; outside the "
                                   "end positions a recovery, only a move inside accepted)"),
    "disable": CommandSpec(NoArgs, "disable the drive (safe output)"),
    "quick-stop": CommandSpec(NoArgs, "jerk-limited stop at the configured deceleration, then disable"),
    "reset-fault": CommandSpec(NoArgs, "clear a latched fault (back to disabled; MDSC's estimates to nominal)"),
    "reset-estimates": CommandSpec(NoArgs, "MDSC's adaptive estimates th^, d0^, beta^, D^ and the estimator's mass scale s back to nominal"),
    "faults": CommandSpec(NoArgs, "the fault history"),
    "move": CommandSpec(MoveArgs, "move to an absolute position [m], done inside tolerance for dwell"),
    "trajectory": CommandSpec(TrajectoryArgs, "start a trajectory relative to the current position"),
    "controller": CommandSpec(ControllerArgs, "switch the control law, bumplessly"),
    "gains": CommandSpec(GainsArgs, "set gains of one law, validated like the config"),
    "record": CommandSpec(RecordArgs, "start or stop telemetry recording", True),
    "reload": CommandSpec(NoArgs, "reload gains and limits from the config file (what SIGHUP does)", True),
}


def _gains_class(kind: str) -> type:
    return type(ControllerConfig().gains(kind))


def validate_gains(kind: str, values: Mapping[str, Any], current: Any = None,
                   cfg: Config | None = None, force: bool = False) -> Any:
    """The ``kind`` gains dataclass with ``values`` merged over ``current`` (default: cfg's,
    else the defaults), built and checked like the config; with ``cfg``, the law's root checks
    (Config.check_gains: its filter time constants and its stability conditions at the loop
    period, the latter skipped with ``force``) apply too. Raises CommandError."""
    if current is None:
        current = cfg.controller.gains(kind) if cfg is not None else _gains_class(kind)()
    try:
        gains = build(_gains_class(kind), {**to_dict(current), **dict(values)}, path=kind)
        if cfg is not None and kind in CHECKED_LAWS:
            # this law's only: another's gains, forced before, were accepted then (they refused every law's gains)
            cfg.check_gains(kind, gains, force=cfg.controller.force or force)
    except Invalid as exc:
        raise CommandError(f"gains: {exc.key}: {exc.reason}") from None
    except BuildError as exc:
        raise CommandError(f"gains: {exc}") from None
    except (OverflowError, ValueError, TypeError, RecursionError) as exc:
        raise CommandError(f"gains: {kind}: {exc}") from None
    return gains


def _build_args(name: str, schema: type, data: Any) -> Any:
    try:
        return build(schema, data)
    except BuildError as exc:
        reason = exc.reason.replace("unknown key", "unknown argument").replace("missing required key",
                                                                             "missing required argument")
        where = f"{exc.path}: " if exc.path else "args "
        raise CommandError(f"{name}: {where}{reason}") from None
    except (OverflowError, ValueError, TypeError, RecursionError) as exc:
        # e.g. an integer too large for a float: the builder's float() overflows
        raise CommandError(f"{name}: invalid argument: {exc}") from None


def make_command(name: Any, args: Any = None, cfg: Config | None = None) -> Command:
    """Validate one command name and its JSON arguments into a Command, or raise CommandError.

    ``cfg`` (the service's current config) is the base that gains are merged over."""
    if not isinstance(name, str):
        raise CommandError(f"cmd must be a string, got {type(name).__name__}")
    cmd_spec = COMMANDS.get(name)
    if cmd_spec is None:
        hint = difflib.get_close_matches(name, list(COMMANDS), n=1)
        extra = f" (did you mean {hint[0]!r}?)" if hint else f" (known: {', '.join(COMMANDS)})"
        raise CommandError(f"unknown command {name[:40]!r}{extra}")
    built = _build_args(name, cmd_spec.args, {} if args is None else args)
    values = {f.name: getattr(built, f.name) for f in dataclasses.fields(built)}
    if name == "trajectory":
        try:
            values["trajectory"] = trajectory.parse(built.spec)
            values["extent"] = Extent.of(values["trajectory"], cfg.loop.period if cfg is not None else 1e-3)
        except (OverflowError, ValueError, TypeError, RecursionError, OSError) as exc:
            raise CommandError(f"trajectory: {built.spec[:60]!r}: {exc}") from None
    elif name == "gains":
        gains = validate_gains(built.kind, built.values, cfg=cfg, force=built.force)
        values["values"] = {k: getattr(gains, k) for k in built.values}
        values["gains"] = gains
    return Command(name, values)


def _request_id(obj: dict) -> Any:
    req_id = obj.get("id")
    if req_id is None or (isinstance(req_id, int) and not isinstance(req_id, bool)):
        return req_id
    if isinstance(req_id, str) and len(req_id) <= MAX_ID_LEN:
        return req_id
    raise RequestError(f"id must be an integer or a string of at most {MAX_ID_LEN} characters")


def parse_request(line: bytes | str, max_len: int, cfg: Config | None = None) -> tuple[Any, Command]:
    """One JSON request line into (id, Command). Raises RequestError (a CommandError) with a
    one-line reason, and the request id when it could be read; never anything else."""
    if len(line) > max_len:
        raise RequestError(f"request too long: {len(line)} > {max_len} bytes")
    try:
        text = line.decode("utf-8") if isinstance(line, (bytes, bytearray)) else str(line)
        obj = json.loads(text)
    except UnicodeDecodeError:
        raise RequestError("request is not UTF-8") from None
    except (ValueError, RecursionError) as exc:
        raise RequestError(f"invalid JSON: {str(exc).splitlines()[0][:80]}") from None
    if not isinstance(obj, dict):
        raise RequestError(f"request must be a JSON object, got {type(obj).__name__}")
    req_id = _request_id(obj)
    unknown = sorted(str(k) for k in obj if k not in ("id", "cmd", "args"))
    if unknown:
        raise RequestError(f"unknown request key {unknown[0][:40]!r} (known: id, cmd, args)", req_id)
    if "cmd" not in obj:
        raise RequestError("missing cmd", req_id)
    try:
        return req_id, make_command(obj["cmd"], obj.get("args"), cfg)
    except CommandError as exc:
        raise RequestError(str(exc), req_id) from None


# --- the wire form (for ctl and the round trip) -----------------------------------------

def wire_args(cmd: Command) -> dict:
    """The JSON arguments that parse back to ``cmd`` (the inverse of make_command)."""
    args = {k: v for k, v in cmd.args.items() if v is not None and k not in ("trajectory", "gains", "extent")}
    return jsonable(args)


def format_request(req_id: Any, name: str, args: Mapping[str, Any] | None = None) -> bytes:
    """A request line (newline-terminated) for the command socket."""
    obj: dict[str, Any] = {"id": req_id, "cmd": name}
    if args:
        obj["args"] = jsonable(dict(args))
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode() + b"\n"


def format_reply(req_id: Any, ok: bool, result: Any = None, error: str = "") -> bytes:
    """A reply line (newline-terminated): {"id", "ok", "result"} or {"id", "ok", "error"}."""
    obj: dict[str, Any] = {"id": req_id, "ok": bool(ok)}
    if ok:
        obj["result"] = jsonable(result if result is not None else {})
    else:
        obj["error"] = " ".join(str(error).split()) or "refused"
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode() + b"\n"


def jsonable(obj: Any) -> Any:
    """Plain JSON data: enums by value, dataclasses as dicts, tuples as lists, non-finite
    floats as null (strict JSON has no such numbers; null is what every parser reads as "none")."""
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, enum.Enum):
        return jsonable(obj.value)
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(jsonable(k)): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [jsonable(v) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        if isinstance(obj, trajectory.Trajectory):
            return obj.to_spec()
        return jsonable(to_dict(obj))
    item = getattr(obj, "item", None)  # numpy scalars
    if callable(item):
        try:
            return jsonable(item())
        except (TypeError, ValueError):
            pass
    return str(obj)
