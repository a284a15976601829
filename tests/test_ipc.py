"""The loop <-> service transport: real pipes, a real spawned process, junk and back-pressure.

The spawned child here is the service side of the transport only (no socket, no Drive): it
sends commands, checks each reply against its request and reports through its exit code.
The parent plays the loop side with the real LoopEnd, polling without blocking.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import time

from pneuservo.config.loader import load
from pneuservo.daemon import ipc
from pneuservo.daemon.commands import Command, make_command
from pneuservo.trajectory import MAX_PROFILE_ROWS

N = 200


def service_side(end: ipc.ServiceEnd, n: int) -> None:
    """The child: n commands out, n matching replies back, events and status in between."""
    end.hello(True, "test")
    for i in range(1, n + 1):
        assert end.send_command(i, make_command("move", {"position": i * 1e-3}))
    replies: dict[int, tuple] = {}
    events = []
    deadline = time.monotonic() + 20
    while (len(replies) < n or not events) and time.monotonic() < deadline:
        for m in end.wait(0.5):
            if m[0] == "reply":
                replies[m[1]] = m[2:]
            elif m[0] == "event":
                events.append(m)
    ok = (sorted(replies) == list(range(1, n + 1))
          and all(r == (True, {"position": i * 1e-3}, "") for i, r in replies.items())
          and events[0][1] == "state" and events[0][3] == {"state": "enabled"}
          and end.last_status is not None and end.last_status["cycle"] >= 1)
    # then wait for the loop to close: EOF must arrive
    while not end.closed and time.monotonic() < deadline:
        end.wait(0.5)
    os._exit(0 if ok and end.closed else 3)


def test_commands_and_replies_cross_a_spawned_process_in_order():
    loop, service = ipc.make_channels(0)
    proc = multiprocessing.get_context("spawn").Process(target=service_side, args=(service, N))
    proc.start()
    service.close()  # the parent's copies: EOF must depend on the child alone
    assert loop.wait_service(30) == "test"
    answered, cycle = 0, 0
    deadline = time.monotonic() + 20
    while answered < N and time.monotonic() < deadline:
        cycle += 1
        for req_id, cmd in loop.poll_commands(4):
            assert cmd.name == "move"
            loop.reply(req_id, True, {"position": cmd.args["position"]})
            answered += 1
        if cycle % 50 == 0:
            loop.status({"cycle": cycle})
        time.sleep(0.0005)
    loop.status({"cycle": cycle})
    loop.event("state", state="enabled")
    for _ in range(100):  # the ends flush what the pipe would not take at once
        loop.poll_commands()
    loop.close()
    proc.join(20)
    assert answered == N
    assert proc.exitcode == 0
    assert loop.counters()["dropped_replies"] == 0


def exit_at_once(end: ipc.ServiceEnd) -> None:
    end.hello(True, "bye")
    os._exit(0)


def test_the_loop_sees_the_service_die():
    loop, service = ipc.make_channels(0)
    proc = multiprocessing.get_context("spawn").Process(target=exit_at_once, args=(service,))
    proc.start()
    service.close()
    assert loop.wait_service(30) == "bye"
    proc.join(10)
    assert loop.poll_commands() == []
    assert loop.peer_closed
    loop.reply(1, True, {})  # EPIPE is counted, never raised
    loop.event("after")
    assert loop.counters()["dropped_replies"] == 1
    assert loop.counters()["dropped_events"] == 1
    loop.close()


def test_a_service_that_does_not_read_costs_the_loop_dropped_messages_not_time():
    loop, service = ipc.make_channels(0)
    big = {"blob": "x" * 50_000}
    sent = 0
    for _ in range(200):  # 10 MB: far beyond the pipe and the loop's holding buffer
        loop.reply(1, True, big)
        sent += 1
    loop.status(big)
    loop.status({"blob": "x" * 100_000})  # beyond the status slot: dropped, the last one stays
    c = loop.counters()
    assert c["dropped_replies"] > 0 and c["dropped_status"] == 1
    # what was not dropped arrives whole and in order once the service reads
    got = []
    while True:
        msgs = service.receive()
        loop.poll_commands()  # flushes the loop's held-back bytes
        if not msgs:
            break
        got += msgs
    replies = [m for m in got if m[0] == "reply"]
    assert len(replies) == sent - c["dropped_replies"]
    assert all(m[3] == big for m in replies)
    assert service.last_status == big
    loop.close()
    service.close()


def test_junk_on_the_command_pipe_is_counted_and_never_raises():
    loop, service = ipc.make_channels(0)
    fd = service.cmd_fd
    good = pickle.dumps((5, Command("enable", {})))
    os.write(fd, ipc.HEADER.pack(3) + b"abc")  # not a pickle
    os.write(fd, ipc.HEADER.pack(len(good) + 0) + good[:10])  # half a frame
    assert loop.poll_commands() == []
    os.write(fd, good[10:])  # the rest of it
    os.write(fd, ipc._frame(("not", "a", "command")))
    assert loop.poll_commands() == [(5, Command("enable", {}))]
    assert loop.poll_commands() == []
    os.write(fd, ipc.HEADER.pack(ipc.MAX_FRAME + 1) + b"zz")  # a corrupt length
    assert loop.poll_commands() == []
    assert loop.counters()["bad_commands"] == 3
    service.send_command(6, Command("disable", {}))
    assert loop.poll_commands() == [(6, Command("disable", {}))]
    loop.close()
    service.close()


def test_poll_commands_takes_at_most_max_n_per_call():
    loop, service = ipc.make_channels(0)
    for i in range(10):
        service.send_command(i + 1, Command("status", {}))
    got = [len(loop.poll_commands(4)) for _ in range(4)]
    assert got == [4, 4, 2, 0]
    loop.close()
    service.close()


def test_a_large_command_comes_over_several_polls_each_reading_a_bounded_share(tmp_path):
    """A 100k-row profile (4 MB) was read in one poll and unpickled from lists of tuples: 27 ms
    of one cycle. It now comes ipc.LOOP_READ at a time (benchmarks/profile_cost.py times it)."""
    rows = MAX_PROFILE_ROWS
    path = tmp_path / "long.csv"
    path.write_text("".join(f"{k * 1e-3:.3f},{1e-4 * (k % 200):.4f}\n" for k in range(rows)))
    cmd = make_command("trajectory", {"spec": f"profile:file={path}"}, load())
    loop, service = ipc.make_channels(0)
    try:
        assert service.send_command(3, cmd)
        polls, got = 0, []
        while not got and polls < 200:
            before = len(loop._cmd.buf)
            service.flush()
            got = loop.poll_commands()
            polls += 1
            assert len(loop._cmd.buf) - before <= ipc.LOOP_READ  # never more than a share a poll
        frame = len(ipc._frame((3, cmd)))
        assert got and polls >= frame // ipc.LOOP_READ, (polls, frame)
        (req, back), = got
        traj = back.args["trajectory"]
        assert req == 3 and traj.sample(7.3).x == cmd.args["trajectory"].sample(7.3).x
        assert frame <= 41 * rows  # 5 doubles a row (t and 4 coefficients), not 60k tuples
    finally:
        loop.close()
        service.close()


def test_a_service_that_fails_to_start_is_reported_with_its_reason():
    loop, service = ipc.make_channels(0)
    service.hello(False, "another daemon is listening on /x")
    try:
        loop.wait_service(1)
    except ipc.ServiceError as exc:
        assert str(exc) == "service: another daemon is listening on /x"
    else:
        raise AssertionError("no ServiceError")
    loop.close()
    service.close()
