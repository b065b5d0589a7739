"""The reading half of a run directory: :func:`open_run` -> :class:`Run`.

Everything that reads a run goes through here (``bevhil report``, the tests, your own
scripts): meta.json, the timing rows, the plant trace (``trace.csv``, or the MF4's trace
group), the CAN log in column chunks (any format, an MF4, or the spool of an MF4 whose
writer was killed), the events, and :meth:`Run.losses`: what the recording says it lost,
checked against what the files hold.

State of a run (``Run.state``, from meta.json ``recording.state``):
``stopped``          the recorder stopped and wrote its final counts (losses, if any, are
                     in them)
``writer-finished``  the loop's process ended without stopping (killed, crashed); the
                     writer wrote every record it had received and its own counts
``running``          no final part at all: both processes were killed (or the power went);
                     the files hold what was flushed, at most ``flush_interval_s`` short
``not-started``      the writer process could not open the files (``error`` says why)
``unknown``          no meta.json, or one without a ``recording`` part (older runs)
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from bevhil.rt.timing import read_timing
from bevhil.rundir.frames import FrameChunk, iter_frame_chunks
from bevhil.rundir.layout import (
    CAN_FORMATS,
    EVENTS_FILE,
    META_FILE,
    TIMING_FILE,
    TRACE_FILE,
    RunDirError,
    part_name,
)

__all__ = ["Run", "open_run"]


def open_run(path: str | os.PathLike) -> Run:
    """The run directory at ``path`` (a ``latest`` link is followed)."""
    return Run(path)


class Run:
    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_dir():
            raise RunDirError(f"{self.path}: expected a run directory, but it does not exist")
        self.meta: dict = {}
        self.meta_error: str | None = None
        mp = self.path / META_FILE
        if mp.exists():
            try:
                self.meta = json.loads(mp.read_text())
            except (OSError, ValueError) as exc:
                self.meta_error = f"{mp}: expected JSON, but got {exc}"

    # ---- state ----
    @property
    def recording(self) -> dict:
        return self.meta.get("recording") or {}

    @property
    def state(self) -> str:
        return self.recording.get("state") or "unknown"

    @property
    def complete(self) -> bool:
        return self.state == "stopped"

    # ---- files ----
    def can_log_names(self) -> list[str]:
        names = list(self.recording.get("can_logs") or [])
        if not names and self.recording.get("can_log"):
            names = [self.recording["can_log"]]
        if not names:
            names = [p.name for p in sorted(self.path.iterdir())
                     if p.stem == "can" and p.suffix.lower() in CAN_FORMATS]
            names += [p.name[:-len(".part")] for p in sorted(self.path.glob("*.mf4.part"))
                      if p.name[:-len(".part")] not in names]
        return names

    def can_log_path(self, name: str | None = None) -> Path | None:
        """The file to read frames from: the CAN log itself, or, for an MF4 whose writer
        was killed, its spool (``can.mf4.part``). The first CAN log by default; an MF4
        only when it is the only one (python-can's formats keep every frame flushed)."""
        names = self.can_log_names()
        if name is None:
            ordered = [n for n in names if not n.lower().endswith(".mf4")] + \
                      [n for n in names if n.lower().endswith(".mf4")]
            for n in ordered:
                p = self.can_log_path(n)
                if p is not None:
                    return p
            return None
        p = self.path / name
        if p.exists():
            return p
        spool = self.path / part_name(name)
        if name.lower().endswith(".mf4") and spool.exists():
            return spool
        return None

    def frame_chunks(self, name: str | None = None, errors: list | None = None
                     ) -> Iterator[FrameChunk]:
        """The frames of a CAN log of the run (see :meth:`can_log_path`) in chunks."""
        p = self.can_log_path(name)
        if p is None:
            return iter(())
        return iter_frame_chunks(p, errors=errors)

    def frames(self, name: str | None = None) -> list:
        """The frames as :class:`can.Message` (small runs, tests)."""
        return [m for ch in self.frame_chunks(name) for m in ch.messages()]

    def timing(self) -> tuple[dict, np.ndarray]:
        p = self.path / TIMING_FILE
        if not p.exists():
            raise RunDirError(f"{self.path}: expected {TIMING_FILE} in the run directory, "
                              f"but it is missing")
        try:
            return read_timing(p)
        except (OSError, ValueError) as exc:
            raise RunDirError(f"{p}: {exc}") from None

    def trace(self) -> dict[str, np.ndarray]:
        """The plant trace as columns (complete rows of trace.csv; an MF4's trace group if
        there is no trace.csv)."""
        p = self.path / TRACE_FILE
        if p.exists():
            with open(p, newline="") as fh:
                text = fh.read()
            lines = text.split("\n")
            if not text.endswith("\n"):
                lines = lines[:-1]  # a partial last line (killed mid-write)
            rows = list(csv.reader(ln for ln in lines if ln))
            if not rows:
                return {}
            head, body = rows[0], rows[1:]
            arr = np.array([[float(v) for v in r] for r in body if len(r) == len(head)],
                           dtype=np.float64).reshape(-1, len(head))
            return {name: arr[:, i] for i, name in enumerate(head)}
        for name in self.can_log_names():
            if name.lower().endswith(".mf4") and (self.path / name).exists():
                from bevhil.rundir.mf4 import read_mf4_trace  # noqa: PLC0415 (MDF4 only: can.io.mf4 loads asammdf (the optional mf4 extra))

                tr = read_mf4_trace(self.path / name)
                if tr is not None:
                    return tr
        raise RunDirError(f"{self.path}: expected {TRACE_FILE} (or an MF4 with a trace "
                          f"group) in the run directory, but it is missing")

    def events(self) -> list[dict]:
        p = self.path / EVENTS_FILE
        if not p.exists():
            return []
        out = []
        for line in p.read_text(errors="replace").splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:
                continue  # a partial last line
        return out

    # ---- losses ----
    def on_disk(self) -> dict:
        """What the files hold: timing rows, complete trace lines, event lines."""
        out: dict = {}
        p = self.path / TIMING_FILE
        if p.exists():
            try:
                _, rows = self.timing()
                out[TIMING_FILE] = int(rows.shape[0])
            except RunDirError:
                out[TIMING_FILE] = 0
        p = self.path / TRACE_FILE
        if p.exists():
            text = p.read_bytes()
            out[TRACE_FILE] = max(0, text.count(b"\n") - 1)
        p = self.path / EVENTS_FILE
        if p.exists():
            out[EVENTS_FILE] = p.read_bytes().count(b"\n")
        return out

    def losses(self, frames_read: int | None = None, read_errors: list | None = None
               ) -> list[dict]:
        """Every loss the run knows of: ``{"file", "stream", "count", "reason"}`` (``count``
        None where it is unknown). ``frames_read``: frames read from the main CAN log (to
        check it against meta.json), ``read_errors``: why reading it stopped early."""
        out: list[dict] = []
        rec = self.recording
        state = self.state
        if self.meta_error:
            out.append({"file": META_FILE, "stream": None, "count": None,
                        "reason": self.meta_error})
        if state == "running":
            out.append({"file": None, "stream": None, "count": None, "reason": (
                "the run ended without the final part of meta.json (both processes killed, "
                "or the power went): every file holds what was flushed, up to "
                "recording.flush_interval_s before the end; counts unknown")})
        elif state == "not-started":
            out.append({"file": None, "stream": None, "count": None, "reason": (
                f"the recorder could not start: {self.recording.get('error')}; nothing was "
                f"recorded")})
        elif state == "writer-finished":
            out.append({"file": None, "stream": None, "count": None, "reason": (
                "the loop's process ended without stopping the recording (killed or "
                "crashed): the writer wrote everything it had received; what the loop had "
                "not handed over yet (at most one push interval of frames and the rows "
                "since the last flush) is lost, uncounted")})
        elif state == "unknown" and not self.meta_error:
            out.append({"file": META_FILE if (self.path / META_FILE).exists() else None,
                        "stream": None, "count": None, "kind": "unchecked",
                        "reason": "no recording counts in meta.json (an older or a "
                                  "hand-made run): losses cannot be checked"})
        files = rec.get("files") or {}
        for name, f in files.items():
            miss = f.get("missing")
            if not miss and not f.get("error"):
                continue
            parts = []
            if f.get("dropped_in_loop"):
                parts.append(f"{f['dropped_in_loop']} dropped in the loop's process "
                             f"(buffer full: the writer was behind or gone)")
            if f.get("not_delivered"):
                parts.append(f"{f['not_delivered']} never reached the writer")
            if f.get("lost_in_file"):
                parts.append(f"{f['lost_in_file']} not written to the file")
            err = f.get("error")
            if err:
                parts.append(f"{err.get('code') or 'error'} ({err.get('message')}) while "
                             f"{err.get('while', 'writing')}")
            out.append({"file": name, "stream": f.get("stream"), "count": miss,
                        "reason": "; ".join(parts) or "missing"})
        if not files and rec:  # meta.json of an older recorder
            for key, name, stream in (("dropped_frames", rec.get("can_log"), "frames"),
                                      ("trace_dropped_rows", TRACE_FILE, "trace"),
                                      ("timing_dropped_rows", TIMING_FILE, "timing")):
                if rec.get(key):
                    out.append({"file": name, "stream": stream, "count": rec[key],
                                "reason": "dropped"})
            if rec.get("writer_error"):
                out.append({"file": None, "stream": None, "count": None,
                            "reason": str(rec["writer_error"])})
        for e in rec.get("errors") or []:
            if "file" not in e:  # the recorder's own (deadline, writer gone)
                out.append({"file": None, "stream": None, "count": None,
                            "reason": e.get("message")})
        # the files against the counts
        disk = self.on_disk()
        for name in (TIMING_FILE, TRACE_FILE):
            f = files.get(name)
            if f and f.get("written") is not None and name in disk \
                    and disk[name] < f["written"]:
                out.append({"file": name, "stream": f.get("stream"),
                            "count": f["written"] - disk[name],
                            "reason": f"the file holds {disk[name]} rows, meta.json says "
                                      f"{f['written']} were written"})
        main = self.can_log_path()
        if main is not None and main.name.endswith(".part"):
            out.append({"file": main.name[:-len(".part")], "stream": "frames", "count": None,
                        "reason": f"not written (its writer was killed before the run "
                                  f"closed): the frames are read from its spool "
                                  f"{main.name}; bevhil.rundir.mf4_from_spool() writes it"})
        if main is not None and frames_read is not None:
            f = files.get(main.name) or {}
            written = f.get("written")
            if written is not None and frames_read < written:
                out.append({"file": main.name, "stream": "frames",
                            "count": written - frames_read,
                            "reason": f"readable to frame {frames_read} of {written} written"
                                      + (f" ({read_errors[0]})" if read_errors else "")})
            elif read_errors:
                out.append({"file": main.name, "stream": "frames", "count": None,
                            "reason": f"reading stopped after frame {frames_read}: "
                                      f"{read_errors[0]}"})
        for e in out:
            e.setdefault("kind", "loss")
        return out

    def summary(self, frames_read: int | None = None, read_errors: list | None = None
                ) -> dict:
        """The recording part of ``bevhil report``."""
        losses = self.losses(frames_read, read_errors)
        rec = self.recording
        main = self.can_log_path()
        return {"state": self.state, "complete": self.complete,
                "loss": any(e["kind"] == "loss" for e in losses), "losses": losses,
                "can_log": str(main) if main else None,
                "frames_read": frames_read,
                "files": rec.get("files") or {}, "events": len(self.events())}
