"""Run directories: one module that writes them and reads them back.

* :mod:`~bevhil.rundir.layout`: the file names, the CAN log name rules (``check_can_log``,
  ``check_recording``);
* :mod:`~bevhil.rundir.create`: a new time-stamped folder per start (``new_run_dir``, the
  ``latest`` link) or a given empty one (``claim_run_dir``); never an earlier run's;
* :mod:`~bevhil.rundir.atomic`: files written whole (temporary file, fsync, rename);
* :mod:`~bevhil.rundir.records`: the byte records the loop sends its writer process;
* :mod:`~bevhil.rundir.writer`: every file of a run on its own (:class:`RunFiles`), with
  exact counts and errors per file, and meta.json's ``recording`` part;
* :mod:`~bevhil.rundir.mf4`: the ASAM MDF4 CAN log and trace, written and read with asammdf;
* :mod:`~bevhil.rundir.frames`: CAN frames in column chunks from any CAN log;
* :mod:`~bevhil.rundir.reader`: :func:`open_run` -> :class:`Run` (meta, timing, trace,
  frames, events, losses).

The loop's side of the writing is :class:`bevhil.rt.recorder.Recorder`.
"""

from bevhil.rundir.atomic import fsync_dir, write_atomic, write_json_atomic
from bevhil.rundir.create import claim_run_dir, new_run_dir, point_latest, release_if_unused
from bevhil.rundir.layout import (
    CAN_FORMATS,
    EVENTS_FILE,
    LATEST,
    META_FILE,
    TIMING_FILE,
    TRACE_FILE,
    RunDirError,
    can_log_names,
    check_can_log,
    check_recording,
)
from bevhil.rundir.reader import Run, open_run


def mf4_from_spool(*args, **kw):
    """See :func:`bevhil.rundir.mf4.mf4_from_spool`."""
    # imported on use: can.io.mf4 loads asammdf (an optional dependency, slow to import)
    from bevhil.rundir.mf4 import mf4_from_spool as f  # noqa: PLC0415

    return f(*args, **kw)


__all__ = ["CAN_FORMATS", "EVENTS_FILE", "LATEST", "META_FILE", "TIMING_FILE", "TRACE_FILE",
           "RunDirError", "Run", "can_log_names", "check_can_log", "check_recording",
           "claim_run_dir", "fsync_dir", "mf4_from_spool", "new_run_dir", "open_run",
           "point_latest", "release_if_unused", "write_atomic", "write_json_atomic"]
