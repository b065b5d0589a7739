"""The sweep on dask.distributed: a LocalCluster (threads, loopback) gives the same table."""

from __future__ import annotations

import io

import numpy as np
import pytest

pytest.importorskip("distributed")

from bevhil.sweep.dask_runner import run_dask  # noqa: E402
from bevhil.sweep.runner import Progress, run_local  # noqa: E402
from bevhil.sweep.spec import spec_from_dict  # noqa: E402

SPEC = {"sweep": {"base": "paper-2010.toml", "chunk_size": 2},
        "metrics": {"accel_time_limit_s": 15.0},
        "parameters": {"vehicle.gear_ratio": [7.0, 9.0, 11.0], "vehicle.mass_kg": [1500.0, 1700.0]}}


def test_local_cluster_matches_in_process_run():
    spec = spec_from_dict(SPEC, "s.toml", root="configs")
    buf = io.StringIO()
    res = run_dask(spec, n_workers=2, processes=False,
                   progress=Progress(spec.size, stream=buf, tty=False, every_s=0.0))
    ref = run_local(spec)
    assert res.names == ref.names
    for name in ref.names:
        np.testing.assert_array_equal(res[name], ref[name], err_msg=name)
    lines = buf.getvalue().splitlines()
    assert len(lines) == 3 and lines[-1].startswith("sweep: 6/6 configurations (100%)")
