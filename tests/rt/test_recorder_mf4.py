"""Issue 15 §5: MDF4. One run records can.blf and can.mf4; asammdf opens the MF4, decodes
the bus log with the DBC and finds the same frames and values as the BLF (decoded with
cantools), and the plant trace as a channel group with units holding trace.csv's values;
python-can's MF4Reader reads it too; an MF4 whose writer was killed is read from its spool
and can still be written; ``bevhil report`` and ``bevhil jitter`` read MF4 runs."""

from __future__ import annotations

import json
import os
import re
import signal
import time
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

asammdf = pytest.importorskip("asammdf")

from bevhil.reports.capture import analyze_capture  # noqa: E402
from bevhil.rt.recorder import Recorder  # noqa: E402
from bevhil.rundir import mf4_from_spool, open_run  # noqa: E402
from bevhil.rundir.frames import chunks_from_spool  # noqa: E402
from bevhil.rundir.mf4 import TRACE_GROUP, read_mf4_trace, unit_of  # noqa: E402
from bevhil.sim.trace import TRACE_COLUMNS  # noqa: E402

DBC = Path(__file__).resolve().parents[2] / "dbc" / "bevhil.dbc"


@pytest.fixture
def mf4_run(make_loop, ecu, tmp_path):
    """0.5 s of the loop under a manual clock, a MotorCommand every 10 ms (torque 20 N*m,
    Running), recorded to can.blf and can.mf4 at once."""
    run = tmp_path / "run"
    rec = Recorder(run, can_log=("can.blf", "can.mf4"), period_s=1e-3)

    def hook(loop):
        if loop.sched.k % 10 == 5:
            bus.inject(ecu.frame_id, ecu.command(torque=20.0), timestamp=time.time())

    loop, bus, clock = make_loop(duration_s=0.5, recorder=rec, on_cycle=hook)
    res = loop.run()
    return run, res


def _decoded_blf(run: Path):
    db = cantools.database.load_file(str(DBC))
    by_id: dict[int, list] = {}
    for m in can.LogReader(str(run / "can.blf")):
        by_id.setdefault(m.arbitration_id, []).append((m.timestamp, db.decode_message(
            m.arbitration_id, bytes(m.data), decode_choices=False)))
    return db, by_id


def test_mf4_bus_log_decodes_to_the_same_frames_and_values_as_the_blf(mf4_run):
    run, res = mf4_run
    db, blf = _decoded_blf(run)
    assert sum(len(v) for v in blf.values()) == res.rx_frames + res.tx_frames > 100
    mdf = asammdf.MDF(str(run / "can.mf4"))
    start = mdf.header.start_time.timestamp()
    ext = mdf.extract_bus_logging({"CAN": [(str(DBC), 0)]})
    seen = set()
    for gi, g in enumerate(ext.groups):
        m = re.search(r"ID=0x([0-9A-F]+)", g.channel_group.acq_name or "")
        assert m, g.channel_group.acq_name
        fid = int(m.group(1), 16)
        seen.add(fid)
        frames = blf[fid]
        msg = db.get_message_by_frame_id(fid)
        for sig in msg.signals:
            s = ext.get(sig.name, group=gi, raw=False)
            if s.samples.dtype.kind in "SUO":  # a value table: compare the numbers
                s = ext.get(sig.name, group=gi, raw=True)
            want = np.array([float(d[sig.name]) for _, d in frames])
            assert s.samples.shape == want.shape, (msg.name, sig.name)
            np.testing.assert_allclose(s.samples.astype(float), want, rtol=0, atol=1e-9,
                                       err_msg=f"{msg.name}.{sig.name}")
            np.testing.assert_allclose(s.timestamps + start, [t for t, _ in frames],
                                       rtol=0, atol=2e-6)
    ext.close()
    mdf.close()
    assert seen == set(blf) >= {0x100, 0x200, 0x210, 0x220, 0x300, 0x310}
    print(f"\nMF4 against BLF: {sum(len(v) for v in blf.values())} frames of {len(seen)} "
          f"messages, every signal equal")


def test_mf4_trace_group_has_units_and_the_csv_values(mf4_run):
    run, _ = mf4_run
    csv = open_run(run).trace()
    tr = read_mf4_trace(run / "can.mf4")
    assert list(tr) == list(TRACE_COLUMNS)
    for col in TRACE_COLUMNS:
        np.testing.assert_allclose(tr[col], csv[col], rtol=1e-9, atol=1e-300,
                                   equal_nan=True, err_msg=col)
    mdf = asammdf.MDF(str(run / "can.mf4"))
    (gi,) = [i for i, g in enumerate(mdf.groups) if g.channel_group.acq_name == TRACE_GROUP]
    units = {c.name: mdf.get(c.name, gi).unit for c in mdf.groups[gi].channels[1:]}
    mdf.close()
    assert units["pack_voltage_v"] == "V" and units["pack_current_a"] == "A"
    assert units["vehicle_speed_m_s"] == "m/s" and units["motor_speed_rad_s"] == "rad/s"
    assert units["motor_torque_nm"] == "N*m" and units["t_s"] == "s"
    assert units["e_pack_j"] == "J" and units["soc"] == "1"
    assert unit_of("flags") == ""


def test_python_can_reads_the_mf4_like_the_blf(mf4_run):
    run, _ = mf4_run
    blf = list(can.LogReader(str(run / "can.blf")))
    mf4 = list(can.LogReader(str(run / "can.mf4")))
    key = lambda m: (round(m.timestamp, 5), m.arbitration_id, bytes(m.data), m.is_rx)  # noqa: E731
    assert sorted(map(key, mf4)) == sorted(map(key, blf))
    ours = open_run(run).frames("can.mf4")
    assert [(m.arbitration_id, bytes(m.data), m.is_rx) for m in ours] == \
        [(m.arbitration_id, bytes(m.data), m.is_rx) for m in blf]
    meta = json.loads((run / "meta.json").read_text())["recording"]
    f = meta["files"]["can.mf4"]
    assert f["written"] == f["offered"] == len(blf) and f["trace_written"] == f["trace_rows"]
    assert not (run / "can.mf4.part").exists()


def test_jitter_and_report_read_an_mf4_run(mf4_run, tmp_path):
    run, _ = mf4_run
    a = analyze_capture(run / "can.mf4", dbc_path=DBC)
    b = analyze_capture(run / "can.blf", dbc_path=DBC)
    assert a["capture"]["reader"] == "bevhil-mf4" and a["frames"] == b["frames"]
    assert [(m["id"], m["direction"], m["count"]) for m in a["messages"]] == \
        [(m["id"], m["direction"], m["count"]) for m in b["messages"]]
    # a run that has only the MF4: bevhil report reads its frames through asammdf
    only = tmp_path / "only"
    only.mkdir()
    for name in ("meta.json", "timing.bin", "can.mf4"):
        (only / name).write_bytes((run / name).read_bytes())
    meta = json.loads((only / "meta.json").read_text())
    meta["recording"]["can_logs"] = ["can.mf4"]
    meta["recording"]["can_log"] = "can.mf4"
    del meta["recording"]["files"]["can.blf"], meta["recording"]["files"]["trace.csv"]
    (only / "meta.json").write_text(json.dumps(meta))
    from bevhil.reports.runreport import build_report

    rep = build_report(only, str(DBC))
    assert rep["can_log"].endswith("can.mf4")
    assert {m["name"]: m["count"] for m in rep["messages"]} == \
        {m["name"]: m["count"] for m in build_report(run, str(DBC))["messages"]}
    assert rep["recording"]["frames_read"] == b["frames"] and not rep["recording"]["loss"]


def test_an_mf4_whose_writer_was_killed_is_read_from_its_spool(tmp_path):
    """The writer dies before the run closes (it writes the MF4 at close): the spool
    can.mf4.part holds every flushed frame and trace row; the reader takes the frames from
    it, says the MF4 is missing, and mf4_from_spool writes the MF4 later."""
    run = tmp_path / "s"
    rec = Recorder(run, can_log="can.mf4", period_s=1e-3, push_interval_s=0.0,
                   flush_interval_s=0.05)
    rec.start({})
    rec.arm_flush(0.0)
    for k in range(300):
        tb = rec.timing
        tb.cur[tb.n, :] = k
        tb.commit()
        if k % 10 == 0:
            tr = rec.trace
            tr.cur[tr.n, :] = k * 1e-3
            tr.commit()
            rec.frame(can.Message(timestamp=1.7e9 + k * 1e-3, arbitration_id=0x210,
                                  data=bytes([k % 256] * 8), is_rx=bool(k % 20),
                                  channel="vcan0"))
        rec.tick(k * 1e-3)
    rec.tick(0.35)
    spool = run / "can.mf4.part"
    end = time.monotonic() + 30
    while time.monotonic() < end and sum(map(len, chunks_from_spool(spool))) < 30:
        time.sleep(0.02)  # until the writer has flushed every frame to the spool
    os.kill(rec.native_id, signal.SIGKILL)
    rec._proc.wait(10)
    rec.stop()
    assert not (run / "can.mf4").exists() and spool.exists()
    r = open_run(run)
    assert r.can_log_path() == spool
    got = r.frames()
    assert [m.data[0] for m in got] == [k % 256 for k in range(0, 300, 10)]
    assert [m.is_rx for m in got] == [bool(k % 20) for k in range(0, 300, 10)]
    assert any("can.mf4.part" in e["reason"] for e in r.losses())
    res = mf4_from_spool(spool)
    assert res == {"frames": 30, "trace_rows": 30}
    assert not spool.exists()
    mf4 = list(can.LogReader(str(run / "can.mf4")))
    assert [bytes(m.data) for m in mf4] == [bytes(m.data) for m in got]
    assert mf4[0].timestamp == pytest.approx(1.7e9, abs=1e-5)
    tr = read_mf4_trace(run / "can.mf4")
    np.testing.assert_allclose(tr["t_s"], np.arange(0, 300, 10) * 1e-3)
