"""The Idempotency-Key of POST /models: the key's rule, and the hash that says whether a replay
is the same request as the first (index/idempotency.py remembers the answers)."""

import hashlib
import json
import re

import numpy as np

from service.errors import InvalidRequest
from service.pointcloud.validation import ValidatedPoints

KEY_HEADER = "Idempotency-Key"
REPLAYED_HEADER = "Idempotent-Replayed"  # "true" on an answer remembered from the first request
KEY_RULE = "1 to 255 printable ASCII characters (a UUID, say), fresh for each new upload"
_KEY = re.compile(r"^[\x21-\x7e]([\x20-\x7e]{0,253}[\x21-\x7e])?$")


def check_key(key: str) -> str:
    if not _KEY.fullmatch(key):
        raise InvalidRequest(f"{KEY_HEADER} must be {KEY_RULE}")
    return key


def request_hash(fields: dict, points) -> str:
    """sha256 of what an upload stores: its fields and its points as float64 values, so the
    same cloud as lists, base64 float32 or a file of those values hashes the same."""
    xyz = points.xyz if isinstance(points, ValidatedPoints) else points
    try:
        values = np.ascontiguousarray(np.asarray(xyz, dtype=np.float64))
    except (TypeError, ValueError):  # ragged lists: refused later; hash their text instead
        values = np.frombuffer(json.dumps(xyz, default=str).encode(), dtype=np.uint8)
    digest = hashlib.sha256(json.dumps(fields, sort_keys=True).encode())
    digest.update(str(values.shape).encode())
    digest.update(values.tobytes())
    return digest.hexdigest()
