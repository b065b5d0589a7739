"""Powertrain sizing sweeps: a spec of swept parameters, batched kernels, metrics, standard
drive cycles, local or Dask runs, results and the Pareto figure (docs/sweep.md)."""

from bevhil._lazy import lazy_exports

_EXPORTS = {
    "Spec": "spec", "load_spec": "spec", "spec_from_dict": "spec", "run_local": "runner",
    "Progress": "runner", "Results": "results", "pareto_front": "results",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
