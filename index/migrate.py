"""Copy a whole catalog from one store to another (`corsair index migrate SRC DST`): an index
folder to PostgreSQL, PostgreSQL to a folder, or folder to folder. Every category (its G,
extractor and scale) and every model (points, local features, global descriptor, its own G,
source) is copied bit for bit.

- A destination that already holds models is refused (NotEmpty) unless `replace`, which makes
  it hold exactly the source's catalog (its other categories are removed); one that already
  holds the same catalog is left alone, so running the copy again changes nothing.
- Versions: a folder keeps the source's versions when none can be reused there (a new folder,
  or one whose seq is below every version copied); PostgreSQL gives each model the seq of its
  change (a version is that seq), in the source's version order, so a client's old ETags no
  longer match after a copy into a database.
- Each destination is written in one step: one manifest replacement, or one transaction.
- Memory: a source's points and features are read on demand (index/model_cache.py), a batch at
  a time into a database; a folder destination is written a category at a time, so it holds
  the largest category's arrays.
"""

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from index import store
from index.store import CadIndex, CategoryData
from index.stores import is_postgres, load_catalog


class NotEmpty(ValueError):
    """The destination holds another catalog, and replacing it was not asked for."""


@dataclass(frozen=True)
class Copied:
    categories: int
    models: int
    removed: int  # the destination's models that the copy replaced or removed
    written: bool  # False: the destination already held the same catalog
    skipped: bool = False  # `if_empty` and the destination held a catalog: nothing done


def migrate(src: str | Path, dst: str | Path, *, replace: bool = False, if_empty: bool = False,
            progress: Callable[[int, int], None] | None = None) -> Copied:  # fmt: skip
    """Copy the catalog at `src` to `dst` (folders or postgresql:// URLs).

    if_empty: leave a destination that holds models as it is (skipped), whatever it holds.
    progress(done, total): called as models are written."""
    if str(src) == str(dst):
        raise ValueError(f"the source and the destination are the same: {src}")
    source = load_catalog(src)
    if not source.categories:
        raise ValueError(f"{src} holds no categories: nothing to copy")
    categories = tuple(cat.data for cat in source.categories.values())
    n_models = sum(len(d.models) for d in categories)
    current = _current(dst)
    held = sum(len(c) for c in current.categories.values()) if current else 0
    if current is not None and held and same_catalog(source, current):
        return Copied(len(categories), n_models, 0, written=False)
    if held and if_empty:
        return Copied(len(categories), n_models, 0, written=False, skipped=True)
    if held and not replace:
        raise NotEmpty(
            f"{dst} already holds another catalog ({held} models); pass --replace to replace it"
        )
    done = 0

    def written(n: int) -> None:
        nonlocal done
        done += n
        if progress is not None:
            progress(done, n_models)

    if is_postgres(dst):
        _to_postgres(str(dst), categories, written)
    else:
        store.write_catalog(Path(dst), categories)
        written(n_models)
    return Copied(len(categories), n_models, held, written=True)


def _current(dst: str | Path) -> CadIndex | None:
    """The catalog at dst, None for a folder that holds no index yet."""
    if not is_postgres(dst) and not (Path(dst) / store.MANIFEST).is_file():
        return None
    return load_catalog(dst)


def _to_postgres(url: str, categories: tuple[CategoryData, ...],
                 written: Callable[[int], None]) -> None:  # fmt: skip
    from index.postgres import connect

    with connect(url) as catalog:
        catalog.write_categories(categories, clear="all", progress=written)


def same_catalog(a: CadIndex, b: CadIndex) -> bool:
    """Both hold the same categories (G, extractor, scale) and the same models by cad_id, their
    arrays bit for bit; versions and the order of the models are not compared."""
    if set(a.categories) != set(b.categories):
        return False
    return all(_same_category(a.categories[n].data, b.categories[n].data) for n in a.categories)


def _same_category(a: CategoryData, b: CategoryData) -> bool:
    head = (a.symmetry_classes, a.extractor, a.scale)
    if head != (b.symmetry_classes, b.extractor, b.scale):
        return False
    theirs = {m.cad_id: m for m in b.models}
    if set(theirs) != {m.cad_id for m in a.models}:
        return False
    return all(_same_model(m, theirs[m.cad_id]) for m in a.models)


def _same_model(a, b) -> bool:
    if (a.source, a.symmetry_classes) != (b.source, b.symmetry_classes):
        return False
    return all(
        x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)
        for x, y in ((a.xyz, b.xyz), (a.local, b.local), (a.global_, b.global_))
    )
