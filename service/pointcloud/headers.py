"""PLY and PCD files checked before open3d reads them: open3d returns a zero-padded cloud for a
truncated PLY or ASCII PCD file (and only logs a warning), so the header is parsed here and the
body's length compared with what it declares. Each check raises ValueError saying what is wrong.
"""

from __future__ import annotations

from dataclasses import dataclass

_PLY_TYPE_SIZES = {
    **dict.fromkeys(("char", "uchar", "int8", "uint8"), 1),
    **dict.fromkeys(("short", "ushort", "int16", "uint16"), 2),
    **dict.fromkeys(("int", "uint", "int32", "uint32", "float", "float32"), 4),
    **dict.fromkeys(("double", "float64"), 8),
}


@dataclass
class _PlyElement:
    """One `element` of a PLY header, with the least bytes / tokens one record can take."""

    name: str
    count: int
    min_bytes: int = 0
    min_tokens: int = 0


def check_ply(raw: bytes) -> bool:
    """Whether the PLY is a mesh (has faces); ValueError if its header or body is broken."""
    fmt, elements, body_start = _parse_ply_header(raw)
    body = raw[body_start:]
    if fmt == "ascii":
        records = [e for e in elements if e.count > 0]
        last_tokens = records[-1].min_tokens if records else 0
        _check_ascii_body(body, sum(e.count for e in elements), last_tokens)
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        _check_binary_body(body, sum(e.count * e.min_bytes for e in elements))
    else:
        raise ValueError(f"unknown PLY format {fmt!r}")
    return any(e.name == "face" and e.count > 0 for e in elements)


def _parse_ply_header(raw: bytes) -> tuple[str, list[_PlyElement], int]:
    """(format, elements, offset of the first data byte)."""
    end = raw.find(b"end_header", 0, 1 << 16)
    if not raw.startswith(b"ply") or end < 0:
        raise ValueError("not a PLY file (no 'ply' ... 'end_header' header)")
    newline = raw.find(b"\n", end)
    body_start = len(raw) if newline < 0 else newline + 1
    fmt, elements = "", []
    for line in raw[:end].decode("ascii", "replace").splitlines()[1:]:
        words = line.split()
        try:
            if words and words[0] == "format":
                fmt = words[1]
            elif words and words[0] == "element":
                elements.append(_PlyElement(words[1], int(words[2])))
            elif words and words[0] == "property":
                _add_ply_property(elements[-1], words)
        except (IndexError, KeyError, ValueError) as exc:
            raise ValueError(f"malformed PLY header line {line.strip()!r}") from exc
    return fmt, elements, body_start


def _add_ply_property(element: _PlyElement, words: list[str]) -> None:
    """Grow the element's minimal record size by one `property [list T T] TYPE NAME` line."""
    if words[1] != "list":
        element.min_bytes += _PLY_TYPE_SIZES[words[1]]
        element.min_tokens += 1
        return
    items = 3 if element.name == "face" else 0  # a face has at least three corners
    element.min_bytes += _PLY_TYPE_SIZES[words[2]] + items * _PLY_TYPE_SIZES[words[3]]
    element.min_tokens += 1 + items


def check_pcd(raw: bytes) -> None:
    """ValueError if a PCD header is missing or its ASCII/binary body is shorter than declared."""
    header, body_start = _parse_pcd_header(raw)
    try:
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(header.get("FIELDS", [])))]
        sizes = [int(s) for s in header.get("SIZE", [])]
        points = int(header["POINTS"][0]) if "POINTS" in header else 0
    except (IndexError, ValueError) as exc:
        raise ValueError("malformed PCD header (COUNT, SIZE or POINTS)") from exc
    data = header["DATA"][0].lower() if header["DATA"] else ""
    if data == "ascii":
        _check_ascii_body(raw[body_start:], points, sum(counts))
    elif data == "binary" and len(sizes) == len(counts):
        stride = sum(s * c for s, c in zip(sizes, counts, strict=True))
        _check_binary_body(raw[body_start:], points * stride)


def _parse_pcd_header(raw: bytes) -> tuple[dict[str, list[str]], int]:
    """({KEY: values} up to and including DATA, offset of the first data byte)."""
    header: dict[str, list[str]] = {}
    offset = 0
    for line in raw[: 1 << 16].split(b"\n"):
        offset += len(line) + 1
        words = line.decode("ascii", "replace").split()
        if not words or words[0].startswith("#"):
            continue
        header[words[0].upper()] = words[1:]
        if words[0].upper() == "DATA":
            return header, min(offset, len(raw))
    raise ValueError("not a PCD file (the header has no DATA line)")


def _check_ascii_body(body: bytes, rows: int, last_min_tokens: int) -> None:
    text = body.rstrip()
    lines = text.count(b"\n") + 1 if text else 0
    if lines < rows:
        raise ValueError(f"file is truncated: the header declares {rows} rows, the data {lines}")
    last = text[text.rfind(b"\n") + 1 :].split()
    if lines == rows and len(last) < last_min_tokens:
        raise ValueError("file is truncated: the last line is incomplete")


def _check_binary_body(body: bytes, min_bytes: int) -> None:
    if len(body) < min_bytes:
        raise ValueError(
            f"file is truncated: the header declares at least {min_bytes} data bytes, "
            f"the file has {len(body)}"
        )
