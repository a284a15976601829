"""Logging through structlog: JSON lines for journald and files, key=value on a terminal.

``configure()`` once per process (the service process and CLI commands; never the loop's
cycle), then ``get_logger(name).info("state", old="disabled", new="enabled")``. Records from
the standard ``logging`` module (python-can, asyncio) go through the same renderer, so a
journal holds one format. Under systemd (``$JOURNAL_STREAM`` names our stream) each JSON line
carries a ``<N>`` syslog prefix, which journald strips and keeps as the entry's priority.
"""

from __future__ import annotations

import enum
import json
import logging
import math
import os
import sys
from typing import Any, Literal, TextIO

import structlog

Format = Literal["auto", "json", "console"]

# syslog priorities journald takes from a "<N>" line prefix
_PRIORITY = {"critical": 2, "exception": 3, "error": 3, "warning": 4, "warn": 4, "info": 6, "debug": 7}

_HANDLER_NAME = "pneuservo"


def _plain(value: Any) -> Any:
    """JSON-safe values: numpy scalars as numbers, enums as their value, NaN/inf as null
    (json.dumps would write the bare NaN token, which no JSON parser accepts)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (str, int, bool)) or value is None:
        return value
    if isinstance(value, enum.Enum):
        return _plain(value.value)
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    item = getattr(value, "item", None)  # numpy scalar
    if callable(item):
        try:
            return _plain(item())
        except (TypeError, ValueError):
            pass
    return str(value)


def _dumps(event: dict, **kw: Any) -> str:
    return json.dumps(_plain(event), allow_nan=False, **kw)


def under_journald(stream: TextIO) -> bool:
    """True if ``stream`` is the socket systemd connected to the journal ($JOURNAL_STREAM = dev:ino)."""
    expect = os.environ.get("JOURNAL_STREAM", "")
    try:
        st = os.fstat(stream.fileno())
    except (AttributeError, OSError, ValueError):
        return False
    return expect == f"{st.st_dev}:{st.st_ino}"


def _journald_prefix(_logger: Any, method: str, line: str) -> str:
    return f"<{_PRIORITY.get(method, 6)}>{line}"


def _keep_callers_keys(_logger: Any, _method: str, event: dict) -> dict:
    """A caller's own ``level`` (a fault's warning/stop/disable) or ``timestamp`` would be
    overwritten by the log's: keep them as ``level_`` and ``timestamp_``."""
    for key in ("level", "timestamp"):
        if key in event:
            event[key + "_"] = event.pop(key)
    return event


def _isatty(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def configure(fmt: Format = "auto", level: str = "info", stream: TextIO | None = None) -> str:
    """Set up structlog and the standard logging root for this process; returns the format chosen.

    ``auto`` is JSON unless ``stream`` (default stderr) is a terminal. Safe to call again
    (e.g. in tests): the previous configuration is replaced, not stacked.
    """
    stream = stream if stream is not None else sys.stderr
    as_json = fmt == "json" or (fmt == "auto" and not _isatty(stream))
    numeric = logging.getLevelName(level.upper())
    if not isinstance(numeric, int):
        raise ValueError(f"log level {level!r}: must be one of debug, info, warning, error, critical")
    shared: list[Any] = [
        structlog.contextvars.merge_contextvars,
        _keep_callers_keys,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        structlog.processors.StackInfoRenderer(),
    ]
    tail: list[Any]
    if as_json:
        tail = [structlog.processors.ExceptionRenderer(  # locals would put config and buffers in the journal
            structlog.tracebacks.ExceptionDictTransformer(show_locals=False)),
            structlog.processors.JSONRenderer(serializer=_dumps)]
        if under_journald(stream):
            tail.append(_journald_prefix)
    else:
        tail = [structlog.dev.ConsoleRenderer(colors=_isatty(stream), sort_keys=False)]
    structlog.configure(
        processors=shared + tail,
        wrapper_class=structlog.make_filtering_bound_logger(numeric),
        logger_factory=structlog.PrintLoggerFactory(stream),
        cache_logger_on_first_use=False,
    )
    root = logging.getLogger()
    for h in [h for h in root.handlers if h.get_name() == _HANDLER_NAME]:
        root.removeHandler(h)
    handler = logging.StreamHandler(stream)
    handler.set_name(_HANDLER_NAME)
    handler.setFormatter(structlog.stdlib.ProcessorFormatter(
        foreign_pre_chain=[structlog.stdlib.add_logger_name] + shared,
        processors=[structlog.stdlib.ProcessorFormatter.remove_processors_meta] + tail,
    ))
    root.addHandler(handler)
    root.setLevel(numeric)
    return "json" if as_json else "console"


def get_logger(name: str | None = None, **context: Any) -> Any:
    """A structlog logger bound to ``logger=name`` and any other context (e.g. pid, rig)."""
    if name is not None:
        context = {"logger": name, **context}
    return structlog.get_logger().bind(**context)
