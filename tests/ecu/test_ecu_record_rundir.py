"""Issue 15: the reference ECU's record goes through bevhil.rundir: an earlier record is
never overwritten, nothing is created before the first rows, the summary is whole."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bevhil.ecu.runlog import ECU_COLUMNS, EcuRunLog
from bevhil.rundir import RunDirError


def test_an_earlier_ecu_record_is_refused_and_kept(tmp_path):
    rec = EcuRunLog(tmp_path / "ecu")
    rec.write_rows(np.zeros((3, len(ECU_COLUMNS))))
    rec.close({"ok": True})
    before = (tmp_path / "ecu" / "ecu.csv").read_bytes()
    with pytest.raises(RunDirError, match=r"ECU record .*ecu: expected a folder without an "
                                          r"earlier ECU record, but got one holding ecu.csv, "
                                          r"ecu-summary.json \(records are never overwritten\)"):
        EcuRunLog(tmp_path / "ecu")
    assert (tmp_path / "ecu" / "ecu.csv").read_bytes() == before
    assert json.loads((tmp_path / "ecu" / "ecu-summary.json").read_text()) == {"ok": True}


def test_nothing_is_created_before_the_first_rows(tmp_path):
    """An ECU started next to a plant that is still starting must not make the plant's
    new run folder non-empty: the folder appears with the first rows."""
    rec = EcuRunLog(tmp_path / "run" / "ecu")
    assert not (tmp_path / "run").exists()
    rec.write_rows(np.ones((2, len(ECU_COLUMNS))))
    lines = (tmp_path / "run" / "ecu" / "ecu.csv").read_text().splitlines()
    assert lines[0] == ",".join(ECU_COLUMNS) and len(lines) == 3
    rec.close(None)
    assert not (tmp_path / "run" / "ecu" / "ecu-summary.json").exists()
    assert not [p for p in (tmp_path / "run" / "ecu").iterdir() if ".tmp-" in p.name]
