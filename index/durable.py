"""Writes that survive a power loss once they return: a file is fsynced before it is renamed
into place, and the folder that holds it is fsynced after the rename, because a rename lives in
the folder's entries, not in the file (without that fsync an acknowledged write can roll back).
"""

import json
import os
import secrets
from pathlib import Path


def fsync_dir(folder: Path) -> None:
    """Make the entries of `folder` (files created, renamed or removed in it) durable."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_files(folder: Path) -> None:
    """Make every file of `folder` and the folder's own entries durable."""
    for path in folder.iterdir():
        with open(path, "rb") as f:
            os.fsync(f.fileno())
    fsync_dir(folder)


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Replace `path` with `data`: a reader sees the old or the new content, never a mix."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def write_json_atomic(path: Path, obj: dict) -> None:
    write_bytes_atomic(path, json.dumps(obj, indent=2).encode())
