"""The command set: request parsing, argument schemas, one-line refusals, round trips."""

from __future__ import annotations

import dataclasses

import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pneuservo.config import load
from pneuservo.daemon.commands import (COMMANDS, Command, RequestError, format_reply, format_request,
                                       make_command, parse_request, validate_gains, wire_args)
from pneuservo.errors import CommandError
from pneuservo.trajectory import Sine

MAX = 4096
CFG = load()


def req(obj: object) -> bytes:
    return json.dumps(obj).encode()


def refusal(line: bytes | str, cfg=None) -> RequestError:
    with pytest.raises(RequestError) as info:
        parse_request(line, MAX, cfg)
    msg = str(info.value)
    assert "\n" not in msg
    return info.value


def test_move_is_typed_with_defaults_left_to_the_drive():
    req_id, cmd = parse_request(req({"id": 7, "cmd": "move", "args": {"position": 0.05, "vmax": 1}}), MAX)
    assert req_id == 7
    assert cmd == Command("move", {"position": 0.05, "vmax": 1.0, "amax": None, "jmax": None,
                                   "tolerance": None, "dwell": None})
    assert isinstance(cmd.args["vmax"], float)


def test_every_command_without_required_args_parses():
    for name, spec in COMMANDS.items():
        if spec.args.__dataclass_fields__:
            continue
        _, cmd = parse_request(req({"id": 1, "cmd": name}), MAX)
        assert cmd == Command(name, {})


@pytest.mark.parametrize("obj, expected", [
    ({"id": 1, "cmd": "mvoe"}, "unknown command 'mvoe' (did you mean 'move'?)"),
    ({"id": 1, "cmd": "move", "args": {"positon": 0.1}}, "move: positon: unknown argument (did you mean 'position'?)"),
    ({"id": 1, "cmd": "move"}, "move: position: missing required argument"),
    ({"id": 1, "cmd": "move", "args": {"position": -0.1}}, "move: position: must be >= 0.0 m, got -0.1"),
    ({"id": 1, "cmd": "move", "args": {"position": "far"}}, "move: position: must be a number, got 'far'"),
    ({"id": 1, "cmd": "move", "args": {"position": 0.1, "dwell": -1}}, "move: dwell: must be >= 0 s, got -1.0"),
    ({"id": 1, "cmd": "move", "args": {"position": 10 ** 400}}, "move: invalid argument:"),
    ({"id": 1, "cmd": "move", "args": [0.1]}, "move: args must be a mapping, got list"),
    ({"id": 1, "cmd": "controller", "args": {"kind": "psd"}}, "controller: kind: must be one of pid, dsc, mdsc, ffopid"),
    ({"id": 1, "cmd": "record", "args": {"action": "strat"}}, "(did you mean 'start'?)"),
    ({"id": 1, "cmd": "trajectory", "args": {"spec": "sin:amplitude=0.1"}}, "unknown kind 'sin' (did you mean 'sine'?)"),
    ({"id": 1, "cmd": "trajectory", "args": {"spec": "sine:frequency=-1"}}, "frequency: must be > 0"),
    ({"id": 1, "cmd": "gains", "args": {"kind": "mdsc", "values": {"k1": -3}}}, "gains: mdsc.k1: must be > 0 1/s, got -3.0"),
    ({"id": 1, "cmd": "gains", "args": {"kind": "dsc", "values": {"k9": 1}}}, "gains: dsc.k9: unknown key"),
    ({"id": 1, "cmd": "gains", "args": {"kind": "mdsc", "values": {"beta_range": [4, 1]}}}, "gains: mdsc.beta_range"),
    ({"id": 1, "cmd": 5}, "cmd must be a string, got int"),
    ({"id": 1}, "missing cmd"),
    ({"id": 1, "cmd": "status", "extra": 1}, "unknown request key 'extra'"),
    ({"id": 1, "cmd": "status", "args": {"verbose": True}}, "status: verbose: unknown argument"),
])
def test_refusals_name_the_command_the_argument_and_the_reason(obj, expected):
    err = refusal(req(obj))
    assert expected in str(err)
    assert err.req_id == 1 or "id" not in obj


@pytest.mark.parametrize("line, expected", [
    (b"{", "invalid JSON"),
    (b"\xff\xfe", "request is not UTF-8"),
    (b"[1, 2]", "request must be a JSON object, got list"),
    (b'{"id": true, "cmd": "status"}', "id must be an integer or a string"),
    (b'{"id": "' + b"x" * 65 + b'", "cmd": "status"}', "id must be an integer or a string"),
    (b'{"id": 1, "cmd": "status"}' + b" " * MAX, f"request too long: {MAX + 26} > {MAX} bytes"),
], ids=["truncated", "utf8", "array", "bool-id", "long-id", "too-long"])
def test_malformed_lines_are_refused_in_one_line(line, expected):
    assert expected in str(refusal(line))


def test_nesting_deeper_than_the_recursion_limit_is_invalid_json():
    with pytest.raises(RequestError, match="invalid JSON: maximum recursion depth exceeded"):
        parse_request(b"[" * 100_000 + b"]" * 100_000, 1 << 20)


def test_gains_merge_over_the_current_config_and_its_root_checks():
    _, cmd = parse_request(req({"id": 3, "cmd": "gains", "args": {"kind": "mdsc", "values": {"k1": 80}}}), MAX, CFG)
    assert cmd.args["values"] == {"k1": 80.0}
    assert cmd.args["gains"].k1 == 80.0
    assert cmd.args["gains"].gamma_theta == CFG.controller.mdsc.gamma_theta  # the rest: the config's
    # a filter time constant below two periods passes the section but not the root check
    err = refusal(req({"id": 4, "cmd": "gains", "args": {"kind": "dsc", "values": {"tau2": 0.0015}}}), CFG)
    assert str(err) == ("gains: controller.dsc.tau2: filter time constant 0.0015 s is below two sample "
                        "periods (0.002 s)")
    # over other current gains (the drive's live ones)
    live = validate_gains("dsc", {"k2": 50}, current=validate_gains("dsc", {"k1": 20}))
    assert (live.k1, live.k2) == (20.0, 50.0)
    # a law's forced gains are that law's: another's gains are checked on their own (they were
    # refused for MDSC's k1 dt >= 1)
    forced = dataclasses.replace(CFG, controller=dataclasses.replace(
        CFG.controller, mdsc=validate_gains("mdsc", {"k1": 1e6}, cfg=CFG, force=True)))
    assert validate_gains("dsc", {"k1": 80}, cfg=forced).k1 == 80.0
    assert validate_gains("pid", {"kp": 1.0}, cfg=forced).kp == 1.0
    with pytest.raises(CommandError, match=r"^gains: controller.dsc: breaks the stability condition k1 dt < 1"):
        validate_gains("dsc", {"k1": 2000}, cfg=forced)
    with pytest.raises(CommandError, match=r"^gains: controller.mdsc: breaks the stability condition k1 dt < 1"):
        validate_gains("mdsc", {"k2": 50}, cfg=forced)  # merged over the forced k1, unforced now


def test_trajectory_is_parsed_in_the_service():
    _, cmd = parse_request(req({"id": 1, "cmd": "trajectory", "args": {"spec": "sine:amplitude=0.05,frequency=1"}}), MAX)
    assert cmd.args["trajectory"] == Sine(amplitude=0.05, frequency=1.0)


def test_make_command_is_what_the_loop_uses_for_start_up_commands():
    assert make_command("enable") == Command("enable", {})
    with pytest.raises(CommandError, match="unknown command"):
        make_command("launch")


def test_replies_are_strict_json_on_one_line():
    line = format_reply(9, True, {"x": math.nan, "v": math.inf, "s": (1, 2)})
    assert line.endswith(b"\n") and line.count(b"\n") == 1
    assert json.loads(line) == {"id": 9, "ok": True, "result": {"x": None, "v": None, "s": [1, 2]}}
    assert json.loads(format_reply(None, False, error="a\nb")) == {"id": None, "ok": False, "error": "a b"}


# --- properties ----------------------------------------------------------------------------

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=4),
    max_leaves=20)
requests = st.fixed_dictionaries(
    {"cmd": st.sampled_from(list(COMMANDS)) | st.text(max_size=12)},
    optional={"id": json_values, "args": json_values | st.dictionaries(
        st.sampled_from(["position", "vmax", "spec", "kind", "values", "action", "path", "dwell"]),
        json_values, max_size=4)})


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_raise_only_command_errors(data):
    try:
        parse_request(data, 256)
    except CommandError as exc:
        assert "\n" not in str(exc)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(requests)
def test_random_json_requests_raise_only_command_errors(obj):
    line = json.dumps(obj).encode()
    try:
        _, cmd = parse_request(line, 1 << 16, CFG)
    except CommandError as exc:
        assert "\n" not in str(exc)
    else:
        assert cmd.name in COMMANDS


finite = st.floats(allow_nan=False, allow_infinity=False)
moves = st.fixed_dictionaries({"position": st.floats(0.0, 10.0)},
                              optional={"vmax": st.floats(1e-3, 100.0), "amax": st.floats(1e-3, 1e4),
                                        "tolerance": st.floats(1e-6, 1.0), "dwell": st.floats(0.0, 3600.0)})
valid = st.one_of(
    st.tuples(st.just("move"), moves),
    st.tuples(st.just("trajectory"), st.builds(
        lambda a, f: {"spec": f"sine:amplitude={a!r},frequency={f!r}"}, finite, st.floats(1e-3, 100.0))),
    st.tuples(st.just("controller"), st.sampled_from(["pid", "dsc", "mdsc", "ffopid"]).map(lambda k: {"kind": k})),
    st.tuples(st.just("gains"), st.builds(lambda k1, kp: {"kind": "pid", "values": {"kp": kp, "ki": k1}},
                                          st.floats(0.0, 1e9), st.floats(0.0, 1e9))),
    st.tuples(st.just("record"), st.sampled_from([{"action": "stop"}, {"action": "start", "path": "a.npy"}])),
    st.tuples(st.sampled_from(["status", "enable", "disable", "quick-stop", "reset-fault", "faults", "reload"]),
              st.just({})),
)


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 2 ** 53) | st.text(max_size=64), valid)
def test_valid_requests_round_trip(req_id, name_args):
    name, args = name_args
    got_id, cmd = parse_request(format_request(req_id, name, args), 1 << 16)
    assert got_id == req_id
    assert cmd.name == name
    again_id, again = parse_request(format_request(got_id, cmd.name, wire_args(cmd)), 1 << 16)
    assert (again_id, again) == (got_id, cmd)
