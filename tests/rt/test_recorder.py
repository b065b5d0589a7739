"""The run directory: CAN logs read back with can.LogReader, trace CSV, timing.bin, meta."""

from __future__ import annotations

import csv
import json

import can
import numpy as np
import pytest

from bevhil.rt.recorder import Recorder
from bevhil.rt.timing import TIMING_COLUMNS, RowBuffer, read_timing
from bevhil.sim.trace import TRACE_COLUMNS


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".log", ".csv"])
def test_can_log_formats_read_back(make_loop, ecu, tmp_path, suffix):
    rec = Recorder(tmp_path / "run", can_log="can" + suffix, period_s=1e-3)

    def hook(loop):
        if loop.sched.k % 10 == 5:
            bus.inject(ecu.frame_id, ecu.command(torque=20.0))

    loop, bus, clock = make_loop(duration_s=0.25, recorder=rec, on_cycle=hook)
    res = loop.run()
    sent = len(bus.sent)
    assert res.rx_frames == 25 and sent == res.tx_frames == 25 + 25 + 13 + 3 + 3
    msgs = list(can.LogReader(str(tmp_path / "run" / ("can" + suffix))))
    assert len(msgs) == res.rx_frames + sent
    ids = [m.arbitration_id for m in msgs]
    assert ids.count(0x100) == 25 and ids.count(0x200) == 25 and ids.count(0x310) == 3
    if suffix in (".asc", ".blf"):  # formats that keep the direction
        assert sum(m.is_rx for m in msgs) == 25
    by_id = {m.arbitration_id: bytes(m.data) for m in msgs}
    assert by_id[0x200] == bytes(bus.frames(0x200)[-1].data)


def test_trace_timing_and_meta(make_loop, tmp_path):
    rec = Recorder(tmp_path / "r", can_log="can.log", period_s=1e-3)
    loop, bus, clock = make_loop({"recording": {"trace_rate_hz": 50.0}}, duration_s=1.0,
                                 recorder=rec)
    res = loop.run()
    with open(tmp_path / "r" / "trace.csv") as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == TRACE_COLUMNS
    assert len(rows) - 1 == 50  # k = 0, 20, ..., 980
    t = np.array([float(r[0]) for r in rows[1:]])
    assert np.allclose(np.diff(t), 0.02)
    head, data = read_timing(tmp_path / "r" / "timing.bin")
    assert head["columns"] == list(TIMING_COLUMNS) and head["period_s"] == 1e-3
    assert data.shape == (res.cycles, len(TIMING_COLUMNS)) == (1000, 9)
    assert np.array_equal(data[:, 0], np.arange(1000))
    assert np.allclose(data[:, 1], np.arange(1000) * 1e-3)
    assert data[:, 5].sum() == res.tx_frames
    assert set(data[:, 8]) == {1.0, 3.0}  # Ready, then SafeState
    meta = json.loads((tmp_path / "r" / "meta.json").read_text())
    assert meta["loop"]["cycles"] == 1000
    assert meta["recording"]["frames_logged"] == res.tx_frames
    assert meta["recording"]["dropped_frames"] == 0
    assert {"kernel", "cpu_count", "python", "numba"} <= set(meta["machine"])
    assert meta["realtime"]["scheduler"] in ("SCHED_OTHER", "SCHED_FIFO")
    assert meta["loop_settings"]["tx_schedule"][0] == {
        "message": "MotorStatus", "frame_id": 0x200, "every_cycles": 10, "phase": 0}


def test_timing_row_flags_overrun(make_loop, tmp_path):
    rec = Recorder(tmp_path / "o", can_log="can.log", period_s=1e-3)

    def hook(loop):
        if loop.sched.k == 7:
            clock.advance(2.2e-3)

    loop, bus, clock = make_loop(duration_s=0.02, recorder=rec, on_cycle=hook)
    loop.run()
    _, d = read_timing(tmp_path / "o" / "timing.bin")
    row7 = d[d[:, 0] == 7][0]
    assert row7[6] == 1.0 and row7[7] == 2.0  # overran, deadlines 8 and 9 dropped
    assert row7[3] == pytest.approx(2.2e-3)
    assert 8 not in d[:, 0] and 9 not in d[:, 0]
    assert d[:, 6].sum() == 1


def test_row_buffer_never_blocks_when_the_writer_is_behind():
    got = []
    rb = RowBuffer(2, 4, 2, lambda item: got.append(item) or True)
    for i in range(20):
        rb.cur[rb.n, 0] = i
        rb.commit()
    # pool of 2: one chunk handed over, the next kept (no array to switch to): rows dropped
    assert len(got) == 1 and rb.dropped_rows == 16
    rb.give_back(got[0][1])
    rb.commit()
    assert rb.rows_total == 21


def test_frame_queue_bounded(tmp_path):
    rec = Recorder(tmp_path / "q", can_log="can.log", queue_size=3)
    for _ in range(5):
        rec.frame(can.Message(arbitration_id=1))
    assert rec.dropped_frames == 2


# ---- the writer process ----
_KILL_SELF = r"""
import os, signal, sys, time
import can
from bevhil.rt.recorder import Recorder
rec = Recorder(sys.argv[1], can_log="can.blf", period_s=1e-3)
rec.start({})
t0 = 1.7e9
for i in range(500):
    rec.frame(can.Message(timestamp=t0 + i * 1e-3, arbitration_id=0x200 + i % 3,
                          data=bytes([i % 256] * 8), is_rx=False, channel="vcan0"))
    rec.trace.cur[rec.trace.n, :] = i
    rec.trace.commit()
rec.trace.hand_over()
assert rec._push_until(time.monotonic() + 30)  # everything is in the pipe: then die

print(rec.native_id, flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_a_killed_loop_process_still_gets_complete_files(tmp_path):
    """SIGKILL of the loop's process: the writer sees its pipe close, writes all it got and
    closes the files properly (the BLF gets its final header: absolute timestamps)."""
    import os
    import subprocess
    import sys
    import time

    run = tmp_path / "k"
    proc = subprocess.run([sys.executable, "-c", _KILL_SELF, str(run)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == -9, proc.stderr
    writer = int(proc.stdout.split()[0])
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.kill(writer, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        pytest.fail("the writer process did not finish after its loop process died")
    msgs = list(can.LogReader(str(run / "can.blf")))
    assert len(msgs) == 500
    assert msgs[0].timestamp == pytest.approx(1.7e9, abs=1e-3)
    assert [m.data[0] for m in msgs] == [i % 256 for i in range(500)]
    rows = list(csv.reader(open(run / "trace.csv")))
    assert rows[0] == list(TRACE_COLUMNS) and len(rows) == 501 and rows[-1][0] == "499"


def test_a_killed_writer_stops_recording_and_is_reported(tmp_path):
    """The writer dies mid-run: frame() keeps returning at once, the frames are counted as
    dropped, stop() names the problem in meta.json, and nothing raises into the loop."""
    import os
    import signal
    import time

    rec = Recorder(tmp_path / "w", can_log="can.log", period_s=1e-3, push_interval_s=0.0)
    rec.start({})
    rec.frame(can.Message(arbitration_id=1, timestamp=1.0))
    rec.tick(0.0)
    os.kill(rec.native_id, signal.SIGKILL)
    rec._proc.wait(10)
    for i in range(50):
        rec.frame(can.Message(arbitration_id=2, timestamp=2.0 + i))
        rec.tick(0.001 * (i + 1))
        time.sleep(0.001)
    rec.stop()
    meta = json.loads((tmp_path / "w" / "meta.json").read_text())["recording"]
    assert meta["writer_error"].startswith("the writer process is gone")
    # the first frame after the kill went into the buffer and was lost with the pipe; the
    # other 49 were refused at once; none had been flushed to can.log before the kill
    assert rec.frames_queued == 2 and rec.dropped_frames == 49
    assert meta["streams"]["frames"]["dropped_in_loop"] == 49
    log = meta["files"]["can.log"]
    assert log["written"] == 0 and log["counted_on_disk"] and meta["dropped_frames"] == 51
    assert meta["loss"] is True and meta["writer"]["reported_end"] is False


def test_a_can_log_name_is_checked_at_once(tmp_path):
    from bevhil.errors import ConfigError

    with pytest.raises(ConfigError, match=r"recording.can_log: expected a file name ending in "
                                          r"\.asc, \.blf, \.csv, \.log, \.mf4 or \.trc, "
                                          r"but got 'can.nosuchformat'"):
        Recorder(tmp_path / "s", can_log="can.nosuchformat")
