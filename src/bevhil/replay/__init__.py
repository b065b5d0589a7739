"""Replay: a recorded bench run re-simulated offline, bit for bit (docs/replay.md).

* :mod:`~bevhil.replay.record`: what a run folder keeps (``replay/``) and its file formats;
* :mod:`~bevhil.replay.capture`: the loop's side (copies and the initial state at start);
* :mod:`~bevhil.replay.pack`: frame rows packed in compiled code;
* :mod:`~bevhil.replay.load`: the record read back, checked for completeness;
* :mod:`~bevhil.replay.engine`: the node and plant stepped from the record;
* :mod:`~bevhil.replay.compare`: the first divergence of two traces or CAN streams;
* :mod:`~bevhil.replay.figure`: the what-if figure (recorded against replayed).

``bevhil.replay.open(run_dir)`` yields the replayed cycles one by one.
"""

from __future__ import annotations

from bevhil.replay.engine import Replay, run_replay

__all__ = ["open", "replay"]


def open(run_dir, config=None, **kw):  # noqa: A001 - the issue's name: bevhil.replay.open
    """A :class:`bevhil.replay.engine.Replay` of *run_dir* (iterate it for the cycles)."""

    return Replay(run_dir, config=config, **kw)


def replay(run_dir, out=None, config=None, **kw):
    """Replay *run_dir* to the end; see :func:`bevhil.replay.engine.run_replay`."""

    return run_replay(run_dir, out=out, config=config, **kw)
