"""Arrays to and from bytea, and the fingerprint of a write for idempotency keys.

Arrays are stored as their raw bytes with shape and dtype beside them, as little-endian float32
(what index.store writes too), so a round trip is bit for bit. Decoded arrays are read-only views
of the fetched bytes: no copy per model.
"""

import hashlib
import json

import numpy as np

from index.store import CadModel

DTYPE = np.dtype("<f4")


def encode(array: np.ndarray) -> tuple[bytes, list[int], str]:
    """array -> (bytes, shape, dtype) as stored."""
    a = np.ascontiguousarray(array, dtype=DTYPE)
    return a.tobytes(), list(a.shape), a.dtype.str


def decode(data: bytes, shape: list[int], dtype: str) -> np.ndarray:
    return np.frombuffer(data, dtype=np.dtype(dtype)).reshape(shape)


def check_model(model: CadModel) -> None:
    """ValueError unless xyz is (N, 3), local (N, C) and global_ (D,), N and D not zero."""
    n = len(model.xyz)
    if model.xyz.ndim != 2 or model.xyz.shape[1] != 3 or n == 0:
        raise ValueError(f"model {model.cad_id!r}: xyz must be (N, 3); got {model.xyz.shape}")
    if model.local.ndim != 2 or len(model.local) != n:
        raise ValueError(
            f"model {model.cad_id!r}: local must be (N, C) with N = {n}; got {model.local.shape}"
        )
    if model.global_.ndim != 1 or model.global_.size == 0:
        raise ValueError(f"model {model.cad_id!r}: global_ must be (D,); got {model.global_.shape}")


def request_hash(operation: str, model: CadModel, **fields: object) -> str:
    """sha256 of everything a write depends on: equal for a replay, different for other content."""
    h = hashlib.sha256()
    header = {
        "operation": operation,
        "category": model.category,
        "cad_id": model.cad_id,
        "source": model.source,
        "symmetry_classes": model.symmetry_classes,
        **fields,
    }
    h.update(json.dumps(header, sort_keys=True, default=str).encode())
    for array in (model.xyz, model.local, model.global_):
        data, shape, dtype = encode(array)
        h.update(f"{shape}{dtype}".encode())
        h.update(data)
    return h.hexdigest()
