"""A generated 20-message, two-bus mapping for bench/bench_node.py.

:func:`write_two_bus_mapping` writes, into a folder, ``bevhil-two-bus.dbc`` (bevhil's own
DBC plus 15 generated BMS messages, ids 0x500..0x50E) and ``two-bus.mapping.toml``:
bevhil's own mapping (MotorCommand, PlantControl and the five statuses on bus ``main``)
plus the 15 BMS messages on bus ``bms``: 20 messages sent, at 10, 20, 50 and 100 ms, with
an alive counter and a CRC-8 SAE J1850 on 8 of them, every signal bound to a plant output
or to a constant. Nothing here is timed; it only makes files.

Usage (to look at them): ``.venv/bin/python bench/node_two_bus.py DIR``.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BEVHIL_DBC = ROOT / "dbc" / "bevhil.dbc"
BEVHIL_MAPPING = ROOT / "src" / "bevhil" / "data" / "bevhil-mapping.toml"
BMS_BASE_ID = 0x500
N_BMS = 15
CYCLES_MS = (10, 20, 50, 100)

# (message stem, DBC signal lines, mapping [tx.signals] lines, protected with counter + CRC)
_KINDS = (
    ("BMS_Cells",
     [' SG_ Cell1 : 0|16@1+ (0.001,0) [0|5] "V" ECU',
      ' SG_ Cell2 : 16|16@1+ (0.001,0) [0|5] "V" ECU',
      ' SG_ Cell3 : 32|16@1+ (0.001,0) [0|5] "V" ECU',
      ' SG_ Counter : 48|4@1+ (1,0) [0|15] "" ECU',
      ' SG_ CRC : 56|8@1+ (1,0) [0|255] "" ECU'],
     ['Cell1 = "cell_voltage"', 'Cell2 = "cell_voltage"', 'Cell3 = "cell_voltage"'], True),
    ("BMS_Pack",
     [' SG_ PackV : 0|16@1+ (0.02,0) [0|1000] "V" ECU',
      ' SG_ PackI : 16|16@1- (0.05,0) [-1000|1000] "A" ECU',
      ' SG_ PackP : 32|16@1- (0.01,0) [-300|300] "kW" ECU',
      ' SG_ Counter : 48|4@1+ (1,0) [0|15] "" ECU',
      ' SG_ CRC : 56|8@1+ (1,0) [0|255] "" ECU'],
     ['PackV = "pack_voltage"', 'PackI = "pack_current"', 'PackP = "pack_power"'], True),
    ("BMS_State",
     [' SG_ SOC : 0|16@1+ (0.01,0) [0|100] "%" ECU',
      ' SG_ OCV : 16|16@1+ (0.02,0) [0|1000] "V" ECU',
      ' SG_ MaxDis : 32|16@1+ (0.05,0) [0|3000] "A" ECU',
      ' SG_ MaxChg : 48|16@1+ (0.05,0) [0|3000] "A" ECU'],
     ['SOC = "soc"', 'OCV = "open_circuit_voltage"', 'MaxDis = "max_discharge_current"',
      'MaxChg = "max_charge_current"'], False),
    ("BMS_Temps",
     [' SG_ T1 : 0|8@1+ (1,-40) [-40|215] "degC" ECU',
      ' SG_ T2 : 8|8@1+ (1,-40) [-40|215] "degC" ECU',
      ' SG_ T3 : 16|8@1+ (1,-40) [-40|215] "degC" ECU',
      ' SG_ T4 : 24|8@1+ (1,-40) [-40|215] "degC" ECU',
      ' SG_ Status : 32|8@1+ (1,0) [0|255] "" ECU',
      ' SG_ Uptime : 40|24@1+ (0.001,0) [0|16777.215] "s" ECU'],
     ['T1 = { value = 25 }', 'T2 = { value = 26 }', 'T3 = { value = 27 }', 'T4 = { value = 28 }',
      'Uptime = "sim_time"'], False),
)


def bms_messages() -> list[dict]:
    """The 15 generated messages: name, id, cycle_ms, DBC lines, mapping lines, E2E."""
    out = []
    for i in range(N_BMS):
        stem, sigs, binds, e2e = _KINDS[i % len(_KINDS)]
        out.append({"name": f"{stem}{i:02d}", "id": BMS_BASE_ID + i,
                    "cycle_ms": CYCLES_MS[i % len(CYCLES_MS)], "signals": sigs,
                    "bindings": binds, "e2e": e2e})
    return out


def write_two_bus_mapping(folder, bms_channel: str = "pair1") -> tuple[Path, Path]:
    """Write the DBC and the mapping into *folder*; returns (mapping path, DBC path)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    msgs = bms_messages()
    text = BEVHIL_DBC.read_text()
    at = text.index("\nCM_ ")
    blocks = "".join(f"BO_ {m['id']} {m['name']}: 8 PLANT\n" + "\n".join(m["signals"]) + "\n\n"
                     for m in msgs)
    dbc = folder / "bevhil-two-bus.dbc"
    dbc.write_text(text[:at] + "\n" + blocks + text[at:])
    base = BEVHIL_MAPPING.read_text().splitlines()
    lines = [f'dbc = "{dbc}"' if ln.startswith("dbc =") else ln for ln in base]
    lines.append("")
    for m in msgs:
        lines += ["[[tx]]", f'message = "{m["name"]}"', 'bus = "bms"', f"cycle_ms = {m['cycle_ms']}"]
        if m["e2e"]:
            lines += ['counter = { signal = "Counter" }',
                      'checksum = { signal = "CRC", scheme = "crc8_sae_j1850" }']
        lines += ["[tx.signals]", *m["bindings"], ""]
    lines += ["[buses.bms]", f'channel = "{bms_channel}"', ""]
    mapping = folder / "two-bus.mapping.toml"
    mapping.write_text("\n".join(lines))
    return mapping, dbc


if __name__ == "__main__":
    m, d = write_two_bus_mapping(sys.argv[1] if len(sys.argv) > 1 else ".")
    print(m)
    print(d)
