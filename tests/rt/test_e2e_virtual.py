"""End to end on python-can's virtual bus, in real time: a scripted ECU thread sends
torque commands; the plant's published speed, voltage, current and SOC behave physically.

Asserts behaviour, never wall-clock times: the time base is the plant's SimTime from
PlantStatus, so skipped cycles on a loaded machine do not matter.
"""

from __future__ import annotations

import threading
import time
import uuid

import can
import numpy as np
import pytest

from bevhil.config import Config
from bevhil.config.load import with_overrides
from bevhil.rt.loop import HilLoop
from bevhil.rt.realtime import RealtimeRequest
from bevhil.rt.recorder import Recorder

TORQUE = 100.0  # N*m at the motor shaft


class EcuThread(threading.Thread):
    """Sends MotorCommand every 10 ms (absolute deadlines) and collects every plant frame."""

    def __init__(self, channel, ecu, codec, torque):
        super().__init__(name="ecu", daemon=True)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.ecu, self.codec, self.torque = ecu, codec, torque
        self.stop = threading.Event()
        self.rx: list[can.Message] = []
        self.sent = 0

    def run(self):
        due = time.monotonic()
        try:
            while not self.stop.is_set():
                data = self.ecu.command(torque=self.torque)
                self.bus.send(can.Message(arbitration_id=self.ecu.frame_id, data=data,
                                          is_extended_id=False))
                self.sent += 1
                due += 0.01
                while (left := due - time.monotonic()) > 0:
                    msg = self.bus.recv(left)
                    if msg is not None:
                        self.rx.append(msg)
            while (msg := self.bus.recv(0.05)) is not None:
                self.rx.append(msg)
        finally:
            self.bus.shutdown()

    def decoded(self, frame_id):
        return [self.codec.decode(frame_id, m.data) for m in self.rx
                if m.arbitration_id == frame_id]


@pytest.mark.slow
def test_torque_from_standstill_on_the_virtual_bus(codec, ecu, tmp_path):
    channel = f"bevhil-e2e-{uuid.uuid4().hex}"
    cfg = with_overrides(Config(), loop={"command_timeout_s": 1.0})
    bus = can.Bus(interface="virtual", channel=channel)
    ecu_thread = EcuThread(channel, ecu, codec, TORQUE)
    rec = Recorder(tmp_path / "run", can_log="can.blf", period_s=1e-3)
    loop = HilLoop(cfg, bus, recorder=rec, duration_s=3.0,
                   realtime=RealtimeRequest(freeze_gc=True))
    loop.prepare()
    ecu_thread.start()
    try:
        res = loop.run()
    finally:
        ecu_thread.stop.set()
        ecu_thread.join(5.0)
        bus.shutdown()
    assert res.command_reasons["OK"] > 100
    plant_status = ecu_thread.decoded(0x310)
    battery = ecu_thread.decoded(0x210)
    motor = ecu_thread.decoded(0x200)
    assert len(plant_status) >= 20

    # Each PlantStatus (k = 4 + 100 j) follows a VehicleStatus (k = 2 + 100 j) by 2 cycles:
    # pair them by order in the frame stream.
    pairs = []
    last_v = None
    for m in ecu_thread.rx:
        if m.arbitration_id == 0x220:
            last_v = codec.decode(0x220, m.data)["VehicleSpeed"] / 3.6
        elif m.arbitration_id == 0x310 and last_v is not None:
            f = codec.decode(0x310, m.data)
            if f["PlantState"] == 2:
                pairs.append((f["SimTime"], last_v))
    t, v = np.array(pairs).T
    sel = t > 0.3  # torque established (first command, current loop of 1 ms)
    a = np.polyfit(t[sel], v[sel], 1)[0]
    p = loop.plant.p
    from bevhil.plant import indices as ix

    m, r, g, j = p[ix.P_MASS], p[ix.P_RADIUS], p[ix.P_GEAR], p[ix.P_JA]
    m_eq = m + j * g ** 2 / r ** 2
    expected = TORQUE * g / (r * m_eq)
    assert a == pytest.approx(expected, rel=0.03)

    # pack current follows the power: V_pack I_pack = V_motor I_motor (converter loss 0).
    # BatteryStatus (k%10 == 1) follows MotorStatus (k%10 == 0) by one cycle: pair each
    # BatteryStatus with the frame right before it when that is a MotorStatus (a skipped
    # cycle breaks a pair, never shifts the pairing).
    pm, pb = [], []
    prev = None
    for msg in ecu_thread.rx:
        if msg.arbitration_id == 0x210 and prev is not None and prev.arbitration_id == 0x200:
            fm, fb = codec.decode(0x200, prev.data), codec.decode(0x210, msg.data)
            pm.append(fm["MotorVoltage"] * fm["MotorCurrent"])
            pb.append(fb["PackVoltage"] * fb["PackCurrent"])
        prev = msg
    pm, pb = np.array(pm), np.array(pb)
    high = pm > 5000.0  # high enough for the 0.5 V / 0.05 A resolutions
    assert high.sum() > 20
    assert np.median(pb[high] / pm[high]) == pytest.approx(1.0, rel=0.01)
    assert np.all(np.abs(pb[high] / pm[high] - 1.0) < 0.03)
    assert all(f["PackCurrent"] > 0 for f in battery[len(battery) // 2:])  # discharging

    soc = np.array([f["SOC"] for f in battery])
    assert soc[-1] < soc[0] - 0.05  # % : falls while motoring
    assert np.all(np.diff(soc) <= 1e-9)
    volts = np.array([f["PackVoltage"] for f in battery])
    assert volts[-1] < volts[0]  # sags under load

    echo = {f["CommandCounterEcho"] for f in motor}
    assert len(echo) == 16  # the echo follows the AliveCounter
