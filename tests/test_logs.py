"""structlog set-up: JSON lines off a terminal (journald), key=value on one, stdlib records too."""

from __future__ import annotations

import io
import json
import logging
import os

import numpy as np
import pytest
import structlog

from pneuservo import logs


@pytest.fixture(autouse=True)
def restore_logging():
    """configure() changes process-wide state: put structlog and the root logger back."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    structlog.reset_defaults()
    root.handlers[:] = handlers
    root.setLevel(level)


def lines(stream: io.StringIO) -> list[str]:
    return stream.getvalue().splitlines()


def test_json_lines_when_not_a_terminal():
    out = io.StringIO()
    assert logs.configure(stream=out) == "json"
    log = logs.get_logger("service", pid=123)
    log.info("state", old="disabled", new="enabled", x=np.float64(0.0125))
    log.warning("fault", code=17, level="stop", value=float("nan"))
    log.debug("not shown at info")
    logging.getLogger("can.interfaces").warning("bus %s is down", "vcan0")
    recs = [json.loads(line) for line in lines(out)]  # every line is strict JSON (no bare NaN)
    assert len(recs) == 3
    assert recs[0] == {**recs[0], "event": "state", "level": "info", "logger": "service", "pid": 123,
                       "old": "disabled", "new": "enabled", "x": 0.0125}
    assert recs[0]["timestamp"].endswith("Z")
    assert recs[1]["value"] is None and recs[1]["code"] == 17
    assert recs[1]["level"] == "warning" and recs[1]["level_"] == "stop"  # the fault's level is kept
    assert recs[2]["event"] == "bus vcan0 is down" and recs[2]["logger"] == "can.interfaces"


def test_exceptions_render_as_one_json_line_without_locals():
    out = io.StringIO()
    logs.configure("json", stream=out)
    secret = "do-not-log-me"  # a local the traceback must not carry
    try:
        raise ValueError(f"bad gains ({len(secret)})")
    except ValueError:
        logs.get_logger("service").exception("reload failed")
    (line,) = lines(out)
    rec = json.loads(line)
    assert rec["level"] == "error" and rec["exception"][0]["exc_type"] == "ValueError"
    assert "do-not-log-me" not in line


def test_key_value_on_a_terminal():
    master, slave = os.openpty()
    try:
        with os.fdopen(slave, "w", closefd=False) as tty:
            assert logs.configure(stream=tty) == "console"
        out = io.StringIO()
        logs.configure("console", level="debug", stream=out)
        logs.get_logger("loop").info("stats", p99=1.25e-05, overruns=0)
        logs.get_logger("loop").debug("detail", n=3)
        first, second = lines(out)
        assert "stats" in first and "p99=1.25e-05" in first and "overruns=0" in first
        assert "[info" in first and "[loop]" in first and not first.lstrip().startswith("{")
        assert "n=3" in second and "[debug" in second
    finally:
        os.close(master)
        os.close(slave)


def test_journald_gets_the_priority_prefix(tmp_path, monkeypatch):
    with open(tmp_path / "journal", "w+") as stream:
        st = os.fstat(stream.fileno())
        monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
        logs.configure(stream=stream)
        logs.get_logger("service").info("ready")
        logs.get_logger("service").error("fault", code=3)
        stream.seek(0)
        info, err = stream.read().splitlines()
    assert info.startswith("<6>{") and json.loads(info[3:])["event"] == "ready"
    assert err.startswith("<3>{") and json.loads(err[3:])["code"] == 3
    monkeypatch.setenv("JOURNAL_STREAM", "0:0")  # another stream: plain JSON
    out = io.StringIO()
    logs.configure(stream=out)
    logs.get_logger().info("x")
    assert lines(out)[0].startswith("{")


def test_reconfiguring_replaces_and_a_bad_level_is_refused():
    a, b = io.StringIO(), io.StringIO()
    logs.configure(stream=a)
    logs.configure(stream=b)
    logging.getLogger("x").warning("once")
    assert a.getvalue() == "" and len(lines(b)) == 1
    with pytest.raises(ValueError, match="log level 'loud'"):
        logs.configure(level="loud")
