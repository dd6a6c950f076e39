"""Model versions on the wire: the ETag of a model and the If-Match preconditions of a write.

A model's ETag is strong and names the model and its version: `"<category>/<cad_id>/<version>"`
(quoted). An If-Match header (RFC 9110, 13.1.1) is `*` (the model must exist) or a list of
entity tags; a write goes ahead only when one of them is the model's current ETag, compared
strongly, so a weak tag (W/"...") and anything that is not an entity tag never match.
"""

import re
from typing import Literal

from index.store import IfMatch

ANY: Literal["*"] = "*"
IfMatchTags = Literal["*"] | tuple[str, ...]  # "*", or the opaque tags given (unquoted)
_TAG = re.compile(r'\s*(W/)?"([\x21\x23-\x7e\x80-\xff]*)"\s*(?:,|$)')


def etag(category: str, cad_id: str, version: int) -> str:
    return f'"{category}/{cad_id}/{version}"'


def parse_if_match(header: str) -> IfMatchTags:
    """The strong entity tags of an If-Match value, or "*"; malformed parts are dropped (they
    match nothing, so a header with nothing else fails its precondition)."""
    if header.strip() == ANY:
        return ANY
    tags, at = [], 0
    while at < len(header):
        found = _TAG.match(header, at)
        if found is None:  # skip to the next list element
            comma = header.find(",", at)
            at = len(header) if comma < 0 else comma + 1
            continue
        if found.group(1) is None:
            tags.append(found.group(2))
        at = found.end()
    return tuple(tags)


def versions(tags: IfMatchTags | None, category: str, cad_id: str) -> IfMatch:
    """The store's precondition for model `cad_id` of `category`: the versions that `tags`
    name for that model (tags of other models name none)."""
    if tags is None or tags == ANY:
        return tags
    prefix = f"{category}/{cad_id}/"
    found = (t.removeprefix(prefix) for t in tags if t.startswith(prefix))
    return frozenset(int(v) for v in found if v.isascii() and v.isdigit())
