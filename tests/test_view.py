"""The live view without a browser: token, decimation, the feed from a real ring, request
validation, and the HTTP server's security checks against a real `pneuservo run`."""

from __future__ import annotations

import http.client
import json
import os
import shutil
import signal
import stat
import subprocess
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import PNEUSERVO, REPO
from pneuservo.cli.ctl import Client
from pneuservo.config.schema import Config
from pneuservo.daemon.commands import RequestError, parse_request
from pneuservo.daemon.server import DaemonConfig
from pneuservo.daemon.telemetry import FIELDS, RECORD, Ring
from pneuservo.errors import CommandError
from pneuservo.view import token
from pneuservo.view.feed import COLUMNS, Decimator, Feed, Hub, encode_rows
from pneuservo.view.link import MAX_BODY, DaemonLink, validate
from pneuservo.view.server import STATIC, TOKEN_HEADER, ViewServer

CALM = ["--set", "safety.overrun_max=1000"]


def records(n: int, start: int = 0) -> np.ndarray:
    r = np.zeros(n, RECORD)
    r["seq"] = np.arange(start, start + n)
    r["t"] = r["seq"] * 1e-3
    r["x"] = 0.1 + 1e-4 * r["seq"]
    r["x_ref"] = 0.1
    r["wake_latency"] = 1e-6 * (r["seq"] % 7)
    r["t_read"], r["t_control"], r["t_write"] = 1e-5, 2e-5, 3e-6
    r["state"] = r["seq"] // 10
    r["p1"] = 2e5
    return r


# --- token ----------------------------------------------------------------------------------

def test_token_file_is_0640_random_and_checked(tmp_path):
    path = tmp_path / "d.token"
    t1 = token.write_token(path)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o640
    assert len(t1) >= 40 and token.read_token(path) == t1
    assert token.check(t1, path) == (True, "")
    ok, why = token.check(None, path)
    assert not ok and "read-only" in why
    ok, why = token.check(t1[:-1] + ("A" if t1[-1] != "A" else "B"), path)
    assert not ok and "wrong token" in why
    assert not token.check("x" * 300, path)[0]
    t2 = token.write_token(path)  # a restarted daemon: the old token stops working
    assert t2 != t1 and not token.check(t1, path)[0] and token.check(t2, path)[0]
    token.remove_token(path, t1)  # not ours any more: left alone
    assert path.exists()
    token.remove_token(path, t2)
    assert not path.exists() and not token.check(t2, path)[0]
    assert not list(tmp_path.iterdir())  # no temporary file left behind


def test_token_path_sits_beside_the_socket_unless_configured():
    assert token.token_path(DaemonConfig(), "/run/pneuservo/pneuservo.sock") == Path("/run/pneuservo/pneuservo.token")
    assert token.token_path(DaemonConfig(token_file="/etc/x.tok"), "/tmp/s.sock") == Path("/etc/x.tok")


# --- decimation and the feed ------------------------------------------------------------------

def test_decimator_means_signals_keeps_latency_maxima_and_carries_partial_buckets():
    d = Decimator(5)
    assert d.push(records(3)) is None  # not a whole bucket yet
    rows = d.push(records(9, start=3))  # 12 records: two rows, 2 carried
    assert rows is not None and rows["t"].size == 2
    np.testing.assert_allclose(rows["t"], [0.002, 0.007])
    np.testing.assert_allclose(rows["x"], [0.1002, 0.1007])
    np.testing.assert_allclose(rows["e"], [0.0002, 0.0007])
    np.testing.assert_allclose(rows["wake"], [4e-6, 6e-6])  # max of seq % 7 over 0..4 and 5..9
    np.testing.assert_allclose(rows["compute"], [3.3e-5, 3.3e-5])
    assert rows["state"].tolist() == [0.0, 0.0] and d.push(records(3, start=12))["t"].size == 1


@settings(max_examples=60, deadline=None)
@given(factor=st.integers(1, 12), cuts=st.lists(st.integers(0, 200), max_size=8))
def test_decimation_does_not_depend_on_how_the_records_arrive(factor, cuts):
    rec = records(200)
    whole = Decimator(factor).push(rec)
    d = Decimator(factor)
    parts = [d.push(p) for p in np.split(rec, sorted(cuts))]
    got = [p for p in parts if p is not None]
    for k in COLUMNS:
        np.testing.assert_allclose(np.concatenate([p[k] for p in got]), whole[k], rtol=0, atol=1e-15)


def test_encode_rows_rounds_for_display_and_turns_non_finite_into_null():
    rows = Decimator(1).push(records(3))
    rows["x"][1] = np.nan
    rows["p1"][2] = np.inf
    out = encode_rows(rows)
    assert out["x"] == [0.1, None, 0.1002] and out["p1"] == [200000, 200000, None]
    json.dumps(out, allow_nan=False)


def test_feed_reads_a_live_ring_and_starts_a_new_epoch_for_a_new_daemon():
    hub = Hub(history=1.0)
    feed = Feed(hub, factor=10)
    ring = Ring.create(1024)
    ring2 = None
    try:
        for r in records(2000)[list(("seq",) + FIELDS)].tolist():  # more than the ring holds
            ring.push(*r[1:])
        assert stat.S_IMODE(os.stat(Path("/dev/shm") / ring.name).st_mode) == 0o640  # the group may read it
        feed.use(ring.name)
        assert feed.poll() == 1023  # the oldest record still safely in the ring onwards
        epoch, newest, cols = hub.since(0)
        # records 977..1999: rows of 977..986, ..., 1987..1996; 1997..1999 wait for their bucket
        assert epoch == 1 and len(cols["t"]) == 102 and cols["t"][-1] == pytest.approx(1.9915)
        for k in range(6):  # 3 s more, in 0.5 s polls: the hub keeps only its 1 s of history
            for r in records(500, start=2000 + 500 * k)[list(("seq",) + FIELDS)].tolist():
                ring.push(*r[1:])
            assert feed.poll() == 500
        kept = hub.since(0)[2]["t"]
        # chunks from 3.5, 4.0, 4.5 s: without the first, 4.0 .. 4.99 s would be less than 1 s
        assert hub.chunk_id == 7 and len(hub.chunks) == 3
        assert kept[0] == pytest.approx(3.5015) and kept[-1] == pytest.approx(4.9915)
        ring.close()  # the daemon stopped
        assert feed.poll() == 0 and feed.ring is None
        ring2 = Ring.create(1024)
        ring2.push(*([0.0] * len(FIELDS)))
        feed.use(ring2.name)
        feed.poll()
        assert hub.epoch == 2 and hub.since(0)[2] is None  # one record: no whole row yet
        feed.use("no-such-ring")
        assert feed.poll() == 0 and "does not exist" in feed.error
    finally:
        for r in (ring, ring2):
            if r is not None:
                r.close()
                r.unlink()
        feed._detach()


# --- request validation -------------------------------------------------------------------

def test_validate_is_the_socket_validation_and_refuses_file_commands():
    cfg = Config()
    assert validate(b'{"id":3,"cmd":"move","args":{"position":0.2}}', cfg) == (3, "move", {"position": 0.2})
    for body in (b'{"cmd":"move","args":{"position":"far"}}', b'{"cmd":"gains","args":{"kind":"dsc",'
                 b'"values":{"k1":-1}}}', b'{"cmd":"enabel"}', b'[1]', b'{"cmd":"move","args":{"positon":1}}'):
        with pytest.raises(RequestError) as ours:
            validate(body, cfg)
        with pytest.raises(RequestError) as socket_side:
            parse_request(body, DaemonConfig().max_line, cfg)
        assert str(ours.value) == str(socket_side.value)
    for name in ("record", "reload"):
        with pytest.raises(RequestError, match=f"{name}: not available from the view"):
            validate(json.dumps({"id": 1, "cmd": name, "args": {"action": "start"} if name == "record"
                                 else {}}).encode(), cfg)
    with pytest.raises(RequestError, match="request too long"):
        validate(b" " * (MAX_BODY + 1), cfg)


@settings(max_examples=200, deadline=None)
@given(st.one_of(st.binary(max_size=200), st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=10),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.sampled_from(["id", "cmd", "args", "position", "x"]),
                                                        c, max_size=4), max_leaves=10).map(
    lambda o: json.dumps(o).encode())))
def test_validate_never_raises_anything_but_a_request_error(body):
    try:
        req_id, name, args = validate(body, None)
    except RequestError as exc:
        assert "\n" not in str(exc)
    else:
        assert isinstance(args, dict) and name in ("status", "faults", "enable", "disable", "quick-stop",
                                                   "reset-fault", "move", "trajectory", "controller", "gains")


def test_an_absent_daemon_is_reported_not_fatal(tmp_path):
    hub = Hub(10.0)
    link = DaemonLink(hub, Feed(hub, 5), tmp_path / "none.sock")
    assert link.poll() is False
    assert hub.status["daemon"] == "unreachable"
    assert hub.status["error"] == f"no daemon answers: tried {tmp_path / 'none.sock'} (no such file)"
    with pytest.raises(CommandError, match="no daemon answers"):
        link.command("enable", {})


def test_a_view_started_before_the_daemon_finds_it_when_it_comes_up(tmp_path):
    """Both find the socket the same way (pneuservo.daemon.paths): here in $XDG_RUNTIME_DIR,
    the first candidate, with no --socket given to either."""
    env = {**os.environ, "XDG_RUNTIME_DIR": str(tmp_path)}
    view = subprocess.Popen(PNEUSERVO + ["view", "--port", "0"], cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    run = None
    try:
        url = json.loads(view.stdout.readline())["url"]

        def status() -> dict:
            with urllib.request.urlopen(url + "api/status", timeout=10) as r:
                return json.loads(r.read())

        assert status()["daemon"] == "unreachable"
        run = subprocess.Popen(PNEUSERVO + ["run", *CALM], cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while (st := status())["daemon"] != "connected":
            assert time.monotonic() < deadline, st
            time.sleep(0.2)
        assert st["service"]["token_file"] == str(tmp_path / "pneuservo.token")
    finally:
        for p in (run, view):
            if p is not None:
                p.send_signal(signal.SIGTERM)
                p.communicate(timeout=30)


def test_cli_refuses_bad_arguments_in_one_line():
    res = subprocess.run(PNEUSERVO + ["view", "--port", "70000"], cwd=REPO, capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 2 and res.stderr == "pneuservo view: --port 70000: must be 0..65535\n"


# --- the HTTP server against a real daemon --------------------------------------------------------

@pytest.fixture(scope="module")
def daemon() -> Iterator[Path]:
    d = Path(tempfile.mkdtemp(prefix="psview-", dir="/tmp"))
    proc = subprocess.Popen(PNEUSERVO + ["run", "--socket", str(d / "s.sock"), *CALM], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while True:
            assert proc.poll() is None, proc.communicate()[1][-2000:]
            assert time.monotonic() < deadline, "the daemon did not come up"
            try:
                c = Client(d / "s.sock", 2.0)
                ok = c.request("status")[0].get("ok")
                c.close()
                if ok:
                    break
            except CommandError:
                pass
            time.sleep(0.1)
        yield d
    finally:
        proc.send_signal(signal.SIGTERM)
        err = proc.communicate(timeout=30)[1]
        assert proc.returncode == 0, f"the daemon (pid {proc.pid}) exited {proc.returncode}: {err[-3000:]}"
        assert not (d / "s.token").exists()  # the daemon removes its token when it stops
        shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(scope="module")
def view(daemon: Path) -> Iterator[ViewServer]:
    hub = Hub(10.0)
    feed = Feed(hub, 5)
    link = DaemonLink(hub, feed, daemon / "s.sock")
    server = ViewServer(("127.0.0.1", 0), hub, link, Config(), 200.0)
    threads = [feed, link, threading.Thread(target=server.serve_forever, args=(0.1,), daemon=True)]
    for t in threads:
        t.start()
    # The daemon's first status reaches the hub within a poll; under load later than a test's
    # first look at it (hub.status was still empty: "state" missing, not "disabled").
    deadline = time.monotonic() + 30
    while "state" not in hub.status and time.monotonic() < deadline:
        time.sleep(0.05)
    try:
        yield server
    finally:
        hub.close()
        server.shutdown()
        server.server_close()
        feed.stop()
        link.stop()


def request(server: ViewServer, method: str, path: str, body: bytes | None = None,
            headers: dict | None = None) -> tuple[int, dict, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", server.server_address[1], timeout=10)
    try:
        conn.request(method, path, body=body, headers={"Content-Type": "application/json", **(headers or {})})
        r = conn.getresponse()
        return r.status, dict(r.getheaders()), r.read()
    finally:
        conn.close()


def command(server: ViewServer, body: dict, tok: str | None = None, **headers) -> tuple[int, dict]:
    h = dict(headers)
    if tok is not None:
        h[TOKEN_HEADER] = tok
    code, _, data = request(server, "POST", "/api/command", json.dumps(body).encode(), h)
    return code, json.loads(data)


def test_page_and_its_files_are_served_with_a_strict_policy(view):
    code, headers, body = request(view, "GET", "/")
    assert code == 200 and b"/static/app.js" in body and b"<script>" not in body  # no inline script
    assert "script-src" not in headers["Content-Security-Policy"]  # default-src 'self' covers scripts
    assert headers["X-Frame-Options"] == "DENY" and headers["X-Content-Type-Options"] == "nosniff"
    code, headers, body = request(view, "GET", "/static/vendor/uplot/uPlot.iife.min.js")
    assert code == 200 and body.startswith(b"/*! https://github.com/leeoniya/uPlot (v1.6.32) */")
    assert b"MIT License" in (STATIC / "vendor/uplot/LICENSE").read_bytes()
    assert request(view, "GET", "/static/../server.py")[0] == 404
    assert request(view, "GET", "/etc/passwd")[0] == 404


def test_a_foreign_host_or_origin_is_refused(view):
    assert request(view, "GET", "/api/status", headers={"Host": "evil.example:80"})[0] == 421
    tok = token.read_token(daemon_token(view))
    code, reply = command(view, {"cmd": "disable"}, tok, Origin="http://evil.example")
    assert code == 403 and "cross-origin" in reply["error"]
    code, _, _ = request(view, "POST", "/api/command", b'{"cmd":"disable"}',
                         {"Content-Type": "text/plain", TOKEN_HEADER: tok})
    assert code == 415  # what a cross-site form could send
    assert request(view, "OPTIONS", "/api/command")[0] == 405  # no CORS preflight is ever granted
    code, _, data = request(view, "POST", "/api/command", b"x" * (MAX_BODY + 1), {TOKEN_HEADER: tok})
    assert code == 413 and b"request too long" in data
    # the refusals of http.server itself come as the view's own, one line of JSON
    code, headers, data = request(view, "TRACE", "/api/command")
    assert code == 501 and headers["Content-Type"] == "application/json", data
    assert json.loads(data) == {"id": None, "ok": False, "error": "Unsupported method ('TRACE')"}
    code, headers, data = request(view, "HEAD", "/api/status")
    assert code == 501 and data == b"" and headers["Content-Type"] == "application/json"  # a HEAD reply has no body
    code, _, data = request(view, "POST", "/api/command", b"{}", {TOKEN_HEADER: tok, "Content-Length": "-5"})
    assert code == 400 and json.loads(data)["error"] == "Content-Length -5: must be >= 0"


def daemon_token(view: ViewServer) -> Path:
    deadline = time.monotonic() + 10
    while view.link.token_file is None and time.monotonic() < deadline:
        time.sleep(0.05)
    return view.token_file()


def test_commands_need_the_daemons_token_and_get_its_reply(view):
    path = daemon_token(view)
    tok = token.read_token(path)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o640 and tok
    code, reply = command(view, {"id": 1, "cmd": "enable"})
    assert code == 401 and reply == {"id": 1, "ok": False, "error": "enable: refused: no token: this page is "
                                                                     "read-only"}
    code, reply = command(view, {"id": 2, "cmd": "enable"}, "not-the-token")
    assert code == 403 and "wrong token" in reply["error"]
    assert view.hub.status.get("state") == "disabled"  # neither reached the daemon
    code, reply = command(view, {"id": 3, "cmd": "faults"})  # read-only: no token needed
    assert code == 200 and reply["ok"] and reply["result"]["faults"] == []
    code, reply = command(view, {"id": 4, "cmd": "gains", "args": {"kind": "dsc", "values": {"k1": -5}}}, tok)
    assert code == 400 and reply["id"] == 4 and reply["error"].startswith("gains: dsc.k1")
    code, reply = command(view, {"id": 5, "cmd": "enable"}, tok)
    assert code == 200 and reply["ok"] and reply["result"]["state"] == "enabled"
    code, reply = command(view, {"id": "m", "cmd": "move", "args": {"position": 0.4}}, tok)
    assert code == 200 and reply["id"] == "m" and not reply["ok"]  # the daemon's own refusal
    assert reply["error"] == "move: position 0.4 m is outside the software end positions [0.005, 0.295] m"
    code, reply = command(view, {"id": 6, "cmd": "disable"}, tok)
    assert code == 200 and reply["result"]["state"] == "disabled"
    code, _, data = request(view, "POST", "/api/auth", b"{}", {TOKEN_HEADER: tok})
    assert code == 200 and json.loads(data)["ok"]
    assert request(view, "POST", "/api/auth", b"{}", {TOKEN_HEADER: "nope"})[0] == 403


def test_the_stream_sends_status_and_decimated_telemetry(view):
    conn = http.client.HTTPConnection("127.0.0.1", view.server_address[1], timeout=10)
    conn.request("GET", "/api/stream")
    r = conn.getresponse()
    assert r.status == 200 and r.getheader("Content-Type") == "text/event-stream"
    events: dict[str, list] = {}
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not ({"hello", "status", "data"} <= set(events)
                                               and len(events["data"]) >= 3):
        line = r.fp.readline().decode()
        if line.startswith("event: "):
            name = line[7:].strip()
            events.setdefault(name, []).append(json.loads(r.fp.readline().decode()[6:]))
    conn.close()
    assert events["hello"][0]["columns"] == list(COLUMNS) and events["hello"][0]["rate"] == 200.0
    assert events["status"][-1]["daemon"] == "connected" and events["status"][-1]["state"] in ("disabled", "enabled")
    t = [x for d in events["data"] for x in d["cols"]["t"]]
    dt = np.diff(t)
    assert len(t) > 50 and np.all(dt > 0) and np.median(dt) == pytest.approx(0.005, abs=1e-4)  # 1 kHz / 5
    x = events["data"][-1]["cols"]["x"]
    assert all(0.0 < v < 0.3 for v in x)


def test_the_token_is_checked_before_the_request_is_parsed_or_a_file_opened(view, tmp_path):
    """The attack: a page without the token sent a trajectory whose profile is a 0600 root
    file, and read the file back through the validation's error. Now the token comes first:
    a refusal names no file content, and a malformed request without a token is a 401, not
    a validation error (so nothing was built)."""
    secret = tmp_path / "shadow"
    secret.write_text("root:SECRET-HASH:19000:0:99999:7:::\n")
    os.chmod(secret, 0o600)
    body = {"id": 9, "cmd": "trajectory", "args": {"spec": f"profile:file={secret}"}}
    for tok, want in ((None, 401), ("not-the-token", 403)):
        code, reply = command(view, body, tok)
        assert code == want and reply["id"] == 9 and "SECRET" not in json.dumps(reply), reply
        assert reply["error"].startswith("trajectory: refused:")
    code, reply = command(view, {"id": 10, "cmd": "gains", "args": {"kind": "nope"}})
    assert code == 401 and reply["id"] == 10  # not a 400: the body was never validated
    code, _, data = request(view, "POST", "/api/command", b"[not json", {})
    assert code == 401
    tok = token.read_token(daemon_token(view))
    code, reply = command(view, body, tok)  # with the token: validated, refused, still no content
    assert code == 400 and "SECRET" not in json.dumps(reply) and "expected 2 columns" in reply["error"]
