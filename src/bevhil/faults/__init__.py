"""Fault injection: what the ECU under test sees when the car misbehaves (docs/faults.md).

The compiled cycle applies the faults (:mod:`bevhil.node.fault_kernels`); this package
defines them (:mod:`.spec`), drives them (:mod:`.engine`, :mod:`.scenario`, :mod:`.server`).
"""

from bevhil.faults.engine import FaultEngine, FaultHandle
from bevhil.faults.spec import KINDS, FaultDef, FaultSpecError

__all__ = ["FaultEngine", "FaultHandle", "FaultDef", "FaultSpecError", "KINDS"]
