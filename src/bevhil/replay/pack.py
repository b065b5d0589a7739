"""Frame rows of the replay record (:data:`bevhil.replay.record.FRAME_DTYPE`) packed in
compiled code: from the node's receive records (python-can path, once per cycle) and from
the raw path's frame rings (the shell, once per drained set)."""

from __future__ import annotations

import numpy as np

from bevhil._jit import njit
from bevhil.node import kernel as kn
from bevhil.replay.record import KIND_RX, KIND_TX_FAILED

__all__ = ["pack_node_rx", "pack_ring_frames"]


@njit(nogil=True)
def pack_node_rx(k, rx_meta, rx_data, nrx, out):
    """The first *nrx* receive records of a cycle *k* as frame rows into *out* (uint8,
    rows x 80); returns *nrx*. The python-can path's per-cycle record."""
    for i in range(nrx):
        o = out[i]
        c = np.uint64(k)
        for j in range(8):
            o[j] = (c >> np.uint64(8 * j)) & np.uint64(0xFF)
        fid = rx_meta[i, kn.R_ID]
        for j in range(4):
            o[8 + j] = (fid >> (8 * j)) & 0xFF
        o[12] = KIND_RX
        o[13] = rx_meta[i, kn.R_BUS]
        o[14] = rx_meta[i, kn.R_FLAGS]
        ln = rx_meta[i, kn.R_LEN]
        o[15] = ln
        for j in range(64):
            o[16 + j] = rx_data[i, j] if j < ln else 0
    return nrx


@njit(nogil=True)
def pack_ring_frames(frames, fdata, nf, out):
    """The raw path's ring frames ``[0, nf)`` as frame rows into *out* (uint8, rows x 80):
    every received frame (kind 0) and every send that failed (kind 1), with the cycle of
    column 6 (``rawio.FR_CYCLE``); returns the rows written."""
    n = 0
    for i in range(nf):
        d = frames[i, 0]
        if d == 0:
            kind = KIND_RX
        elif frames[i, 5] != 0:
            kind = KIND_TX_FAILED
        else:
            continue
        o = out[n]
        c = np.uint64(frames[i, 6])
        for j in range(8):
            o[j] = (c >> np.uint64(8 * j)) & np.uint64(0xFF)
        fid = frames[i, 2]
        for j in range(4):
            o[8 + j] = (fid >> (8 * j)) & 0xFF
        o[12] = kind
        o[13] = frames[i, 1]
        o[14] = frames[i, 3]
        ln = frames[i, 4]
        o[15] = ln
        for j in range(64):
            o[16 + j] = fdata[i, j] if j < ln else 0
        n += 1
    return n
