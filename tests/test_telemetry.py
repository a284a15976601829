"""The telemetry ring across processes, the rotating .npy recordings and their crash safety."""

from __future__ import annotations

import multiprocessing as mp
import pickle
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pneuservo import config as config_mod
from pneuservo.daemon import telemetry as tel
from pneuservo.errors import ConfigError

N_FIELDS = len(tel.FIELDS)


def row(i: int) -> tuple[float, ...]:
    """Record i: t at 1 kHz, every other field a distinct exact function of i."""
    return (i * 1e-3,) + tuple(i * 10.0 + k for k in range(1, N_FIELDS))


def records(start: int, n: int) -> np.ndarray:
    out = np.empty(n, tel.RECORD)
    out["seq"] = np.arange(start, start + n)
    out["t"] = out["seq"] * 1e-3
    for k, name in enumerate(tel.FIELDS[1:], start=1):
        out[name] = out["seq"] * 10.0 + k
    return out


@pytest.fixture
def ring():
    r = tel.Ring.create(1024)
    try:
        yield r
    finally:
        r.close()
        r.unlink()
    assert not Path("/dev/shm", r.name).exists()


def test_push_and_read_back_exact_values(ring):
    reader = tel.Ring.attach(ring.name)
    for i in range(300):
        ring.push(*row(i))
    got, cur = reader.read_since(0)
    assert cur == 300 and reader.lost == 0
    np.testing.assert_array_equal(got, records(0, 300))
    more, cur2 = reader.read_since(cur)
    assert more.size == 0 and cur2 == 300
    part, cur3 = reader.read_since(100, max_n=50)
    assert cur3 == 150 and list(part["seq"][[0, -1]]) == [100, 149]
    reader.close()


def test_a_lapped_reader_is_told_what_it_lost(ring):
    for i in range(3000):
        ring.push(*row(i))
    got, cur = ring.read_since(0)
    # one slot of margin: the slot after the head may be half written by the time we copy
    assert got.size == ring.capacity - 1 and cur == 3000
    assert got["seq"][0] == 3000 - 1023 and ring.lost == 3000 - 1023
    np.testing.assert_array_equal(got, records(1977, 1023))


def test_attach_is_read_only_checks_the_layout_and_pickles_as_a_reader(ring, tmp_path):
    ring.push(*row(0))
    reader = pickle.loads(pickle.dumps(ring))
    assert reader.writer is False and reader.head == 1 and reader.capacity == 1024
    with pytest.raises(TypeError):
        reader.push(*row(1))  # the mapping is PROT_READ
    reader.close()
    reader.close()
    with pytest.raises(tel.TelemetryError, match="does not exist"):
        tel.Ring.attach("pneuservo-no-such-ring")
    other = tel.shared_memory.SharedMemory(create=True, size=4096)
    try:
        with pytest.raises(tel.TelemetryError, match="not a telemetry ring"):
            tel.Ring.attach(other.name)
    finally:
        other.close()
        other.unlink()


def test_close_marks_the_ring_ended_for_readers():
    r = tel.Ring.create(64)
    reader = tel.Ring.attach(r.name)
    r.push(*row(0))
    assert not reader.ended
    r.close()
    r.unlink()
    # an unlinked ring stays mapped in a reader that attached before: it can still drain
    assert reader.ended and reader.read_since(0)[0].size == 1
    reader.close()


@settings(max_examples=40, deadline=None)
@given(capacity=st.integers(2, 64),
       ops=st.lists(st.tuples(st.integers(0, 150), st.integers(1, 200)), min_size=1, max_size=20))
def test_readers_get_each_record_once_in_order_or_count_it_lost(capacity, ops):
    r = tel.Ring.create(capacity)
    try:
        pushed, cursor, got = 0, 0, []
        for n_push, max_n in ops:
            for _ in range(n_push):
                r.push(*row(pushed))
                pushed += 1
            batch, cursor = r.read_since(cursor, max_n=max_n)
            got.append(batch)
        seq = np.concatenate(got)["seq"]
        assert np.all(np.diff(seq) > 0)
        assert cursor <= pushed and seq.size + r.lost == cursor
        assert seq.size == 0 or seq[-1] == cursor - 1
        batch = np.concatenate(got)
        np.testing.assert_array_equal(batch, records(0, pushed)[batch["seq"]])
    finally:
        r.close()
        r.unlink()


def test_time_rotation_splits_at_the_boundary_and_loads_in_order(tmp_path):
    w = tel.Writer(tmp_path / "run.npy", rotate_bytes=0, rotate_seconds=1.0, fsync=False)
    for start in range(0, 3500, 700):  # batches that straddle the boundaries
        w.append(records(start, 700))
    w.close()
    assert [p.name for p in w.paths] == ["run.npy", "run.0001.npy", "run.0002.npy", "run.0003.npy"]
    sizes = [np.load(p).size for p in w.paths]
    assert sizes == [1000, 1000, 1000, 500]
    assert np.load(w.paths[1])["t"][0] == pytest.approx(1.0)
    np.testing.assert_array_equal(tel.load(tmp_path / "run.npy"), records(0, 3500))
    assert w.records == 3500


def test_directory_load_orders_recordings_and_segments(tmp_path):
    for name, start in (("b", 5000), ("a", 0)):
        with tel.Writer(tmp_path / f"{name}.npy", rotate_bytes=1000 * tel.RECORD.itemsize, fsync=False) as w:
            w.append(records(start, 2500))
    assert [p.name for p in tel.segments(tmp_path)] == \
        ["a.npy", "a.0001.npy", "a.0002.npy", "b.npy", "b.0001.npy", "b.0002.npy"]
    all_ = tel.load(tmp_path)
    assert all_.size == 5000 and list(all_["seq"][[0, 2499, 2500, -1]]) == [0, 2499, 5000, 7499]
    assert [p.name for p in tel.segments(tmp_path / "b.0001.npy")] == ["b.0001.npy"]


def test_pandas_reads_a_recording_and_header_length_is_fixed(tmp_path):
    import pandas as pd
    w = tel.Writer(tmp_path / "run.npz", fsync=False)  # the suffix becomes .npy
    assert w.path.name == "run.npy"
    w.append(records(0, 10))
    w.flush()
    size_small = w.path.stat().st_size
    w.append(records(10, 10**5 - 10))
    w.close()
    assert w.path.stat().st_size - size_small == (10**5 - 10) * tel.RECORD.itemsize  # header rewritten in place
    assert tel.load(tmp_path / "run.npz").size == 10**5  # the name the Writer was given finds it
    df = pd.DataFrame(np.load(w.path))
    assert list(df.columns) == ["seq", *tel.FIELDS] and len(df) == 10**5
    assert df["x1"].iloc[12345] == 12345 * 10.0 + tel.FIELDS.index("x1")
    mm = np.load(w.path, mmap_mode="r")
    assert mm.shape == (10**5,) and mm["t"][-1] == pytest.approx(99.999)


def test_a_torn_last_chunk_is_ignored(tmp_path):
    w = tel.Writer(tmp_path / "run.npy", fsync=False)
    w.append(records(0, 3000))
    w.flush()
    # a crash between writing the data and growing the header leaves bytes past the shape
    with open(w.path, "ab") as f:
        f.write(records(3000, 400).tobytes()[:-17])
    np.testing.assert_array_equal(tel.load(w.path), records(0, 3000))
    w._file.close()


CRASHER = """
import os, signal, sys
import numpy as np
sys.path.insert(0, {tests!r})
from test_telemetry import records
from pneuservo.daemon.telemetry import RECORD, Writer
w = Writer({path!r}, rotate_bytes=1200 * RECORD.itemsize, fsync=True)
w.append(records(0, 3000)); w.flush()
w.append(records(3000, 500))      # pending, never flushed
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_sigkill_loses_only_the_unflushed_chunk(tmp_path):
    path = tmp_path / "run.npy"
    code = CRASHER.format(tests=str(Path(__file__).parent), path=str(path))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert proc.returncode == -9, proc.stderr
    got = tel.load(path)
    assert [p.name for p in tel.segments(path)] == ["run.npy", "run.0001.npy", "run.0002.npy"]
    np.testing.assert_array_equal(got, records(0, 3000))


def test_poll_flushes_once_the_interval_has_passed(ring, tmp_path):
    now = [100.0]
    w = tel.Writer(tmp_path / "run.npy", ring, flush_interval=1.0, fsync=False, clock=lambda: now[0])
    for i in range(250):
        ring.push(*row(i))
    assert w.poll() == 250
    assert np.load(w.path).size == 0  # drained but not yet on disk: a crash now loses < 1 s
    now[0] += 0.999
    w.poll()
    assert np.load(w.path).size == 0
    now[0] += 0.001
    w.poll()
    np.testing.assert_array_equal(np.load(w.path), records(0, 250))
    for i in range(250, 300):
        ring.push(*row(i))
    w.close()  # drains and flushes the rest whatever the clock says
    np.testing.assert_array_equal(tel.load(w.path), records(0, 300))
    assert w.records == 300 and w.lost == 0


def test_writer_refuses_appends_after_close(tmp_path):
    w = tel.Writer(tmp_path / "x.npy", fsync=False)
    w.close()
    w.close()
    with pytest.raises(tel.TelemetryError, match="closed"):
        w.append(records(0, 1))
    assert tel.load(tmp_path / "x.npy").size == 0


def drain_to_files(ring: tel.Ring, path: str, rotate_bytes: int, done) -> None:
    """The service's side: poll the ring until the loop has ended it, then close the Writer."""
    w = tel.Writer(path, ring, cursor=0, rotate_bytes=rotate_bytes, flush_interval=0.05, fsync=False)
    while True:
        ended = ring.ended  # read before the drain: whatever came before the end is then taken
        w.poll()
        if ended:
            break
        time.sleep(0.001)
    w.close()
    done.put((w.records, w.lost, [str(p) for p in w.paths]))


def test_100k_records_cross_a_process_boundary_none_lost(tmp_path):
    n = 100_000
    ctx = mp.get_context("spawn")
    ring = tel.Ring.create(1 << 16)
    done = ctx.Queue()
    rotate = 30_000 * tel.RECORD.itemsize
    proc = ctx.Process(target=drain_to_files, args=(ring, str(tmp_path / "run.npy"), rotate, done))
    proc.start()
    try:
        deadline = time.monotonic() + 20
        while not (tmp_path / "run.npy").exists():  # the writer process is up
            assert time.monotonic() < deadline, "the writer process did not start"
            time.sleep(0.01)
        t0 = time.perf_counter()
        for i in range(n):
            ring.push(*row(i))
            if i % 1000 == 999:
                time.sleep(0.001)  # bursts of a second's worth, as fast as the machine allows
        push_s = time.perf_counter() - t0
        ring.close()
        written, lost, paths = done.get(timeout=30)
        proc.join(10)
    finally:
        if proc.is_alive():
            proc.kill()
        ring.close()
        ring.unlink()
    assert proc.exitcode == 0
    assert lost == 0 and written == n, f"{lost} lost in {push_s:.2f} s of pushing"
    assert [Path(p).name for p in paths] == ["run.npy", "run.0001.npy", "run.0002.npy", "run.0003.npy"]
    assert [np.load(p).size for p in paths] == [30_000, 30_000, 30_000, 10_000]
    np.testing.assert_array_equal(tel.load(tmp_path / "run.npy"), records(0, n))


def test_config_section_refuses_bad_values_with_the_key_path():
    assert config_mod.load(None, []).telemetry.ring_capacity == 16384
    with pytest.raises(ConfigError, match=rf"telemetry\.rotate_bytes: must be 0 or at least {64 * tel.RECORD.itemsize} B"):
        config_mod.load(None, ["telemetry.rotate_bytes=100"])
    with pytest.raises(ConfigError, match=r"telemetry\.flush_interval: must be > 0"):
        config_mod.load(None, ["telemetry.flush_interval=0"])
    with pytest.raises(ConfigError, match=r"telemetry\.directory: must not be empty"):
        config_mod.load(None, ["telemetry.directory=''"])
