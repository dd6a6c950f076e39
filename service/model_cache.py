"""A cache of what is derived from one CAD model (its split into parts, its KD-tree and distance
field, its principal frame), shared by retrieval and registration and dropped with the model."""

import threading
import weakref
from functools import partial

import numpy as np


class ModelCache:
    """What the engine derives from one CAD model (its segmentation per G, its KD-tree and
    distance field), computed once and reused across requests.

    Keyed by the identity of one of the model's arrays, held by a weak reference: when an index
    swap drops a model, its entry goes too (so a cached value must not hold its key array). A
    CAD model's split uses a fixed seed, not the request's, so the cache cannot change an answer.
    """

    def __init__(self):
        self._entries: dict[tuple[int, int], tuple[weakref.ref, object]] = {}
        self._lock = threading.Lock()

    def get(self, feats: np.ndarray, g: int, compute):
        key = (id(feats), g)
        with self._lock:
            hit = self._entries.get(key)
        if hit is not None and hit[0]() is feats:
            return hit[1]
        seg = compute()
        with self._lock:
            drop = partial(self._drop, key)
            self._entries[key] = (weakref.ref(feats, drop), seg)
        return seg

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    def _drop(self, key, _ref) -> None:
        with self._lock:
            self._entries.pop(key, None)
