"""The same sweep on dask.distributed: one task per chunk, results streamed back.

A LocalCluster by default (``n_workers`` processes of one thread: each worker owns a core and
runs the serial kernel), or an existing cluster by scheduler address
(``tcp://HOST:8786``). Tasks are submitted all at once and gathered with
``as_completed``, so progress moves as chunks finish, in any order; rows are put back in
spec order at the end. Needs the ``[dask]`` extra (``pip install "bevhil[dask]"``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from bevhil.errors import BevhilError
from bevhil.sweep.results import Results
from bevhil.sweep.runner import Progress, assemble, chunks, evaluate_chunk
from bevhil.sweep.spec import Spec

if TYPE_CHECKING:  # an optional extra: imported when a run needs it (_import)
    from dask.distributed import Client


class DaskUnavailableError(BevhilError):
    """dask.distributed is not installed, or the scheduler cannot be reached."""


def _import():
    try:
        from dask.distributed import Client, LocalCluster, as_completed  # noqa: PLC0415
    except ImportError:
        raise DaskUnavailableError(
            'dask: expected dask.distributed (pip install "bevhil[dask]"), '
            "but it is not installed") from None
    return Client, LocalCluster, as_completed


def run_dask(spec: Spec, scheduler: str | None = None, n_workers: int | None = None,
             processes: bool = True, progress: Progress | None = None,
             client: Client | None = None) -> Results:
    """Run ``spec`` on Dask: ``client`` if given, else ``scheduler``'s cluster, else a
    LocalCluster (loopback only) that is closed afterwards."""
    Client, LocalCluster, as_completed = _import()
    own = []
    if client is None:
        if scheduler:
            try:
                client = Client(scheduler, timeout="10s")
            except OSError as exc:
                raise DaskUnavailableError(
                    f"dask: expected a scheduler at {scheduler}, but got {exc}") from None
        else:
            # processes: TCP on loopback only; threads: in-process comms (no sockets)
            net = {"host": "127.0.0.1"} if processes else {}
            cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1,
                                   processes=processes, dashboard_address=None, **net)
            own.append(cluster)
            client = Client(cluster)
        own.insert(0, client)
    try:
        points = spec.points()
        futures = [client.submit(evaluate_chunk, spec, lo, points[lo:hi], False, pure=False)
                   for lo, hi in chunks(len(points), spec.sweep.chunk_size)]
        parts = []
        for fut in as_completed(futures):
            start, cols = fut.result()
            parts.append((start, cols))
            if progress is not None:
                progress.update(len(next(iter(cols.values()))))
        return assemble(spec, points, parts)
    finally:
        for obj in own:
            obj.close()
