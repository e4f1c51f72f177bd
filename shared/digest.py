"""Digest of a set of named tensors: the identity of a model's weights on the wire and on disk."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping

import numpy as np


def state_digest(state: Mapping[str, np.ndarray]) -> str:
    """SHA-256 over every tensor's name, dtype, shape and little-endian C-order bytes, in name
    order.

    Two states have the same digest exactly when they hold the same names with bit-identical values.
    """
    h = hashlib.sha256()
    for name in sorted(state):
        arr = np.ascontiguousarray(state[name])
        arr = arr.astype(arr.dtype.newbyteorder("<"), copy=False)
        h.update(name.encode())
        h.update(b"\0" + arr.dtype.str.encode() + b"\0")
        h.update(repr(tuple(arr.shape)).encode() + b"\0")
        h.update(memoryview(arr).cast("B"))
    return h.hexdigest()
