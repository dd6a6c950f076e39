"""The `corsair` command: the service's commands (serve, index build|info|migrate, config) are
here; the other parts of the project define theirs beside what they drive and register them
through the entry-point group "corsair.commands" of their pyproject.toml: model/cli.py (train,
export, index demo), bench/cli.py (eval, bench, drill) and the client's (retrieve, register,
models). An install without a part has none of its commands. Heavy imports live inside the
commands so that `--help` is instant.

Examples:
    corsair index build --category chair --source ~/cad/chairs --out my-index
    corsair index migrate my-index postgresql://corsair@db:5432/corsair
    corsair serve --index my-index --host 127.0.0.1 --port 8000
    corsair config
"""

import functools
import logging
import re
from importlib.metadata import entry_points
from pathlib import Path
from typing import Annotated, Any

import typer

PLUGIN_GROUP = "corsair.commands"

app = typer.Typer(
    help="CAD retrieval and symmetry-aided registration (CORSAIR).", no_args_is_help=True
)
index_app = typer.Typer(help="Build and inspect CAD indexes.", no_args_is_help=True)
app.add_typer(index_app, name="index")

IndexDir = Annotated[Path, typer.Option(help="index folder")]
SOURCE_HELP = "folder of CAD files (.obj .off .stl .ply .pcd .npy .xyz .pts), one model each"


def user_errors(command):
    """Report the errors a user can fix (bad paths, unreadable input) as one line, exit code 1."""

    @functools.wraps(command)
    def run(*args, **kwargs):
        from service.errors import CorsairError

        try:
            return command(*args, **kwargs)
        except (CorsairError, FileNotFoundError, ValueError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from None

    return run


def settings_from(**overrides):
    from service.settings import Settings

    return Settings(**{k: v for k, v in overrides.items() if v is not None})


def symmetry_classes_of(settings, category: str, override: int | None) -> int:
    """G of Algorithm 1 for `category`: the override, else the settings' (per category)."""
    m = settings.matching
    return override or m.symmetry_classes.get(category, m.default_symmetry_classes)


@app.command()
@user_errors
def serve(
    index: Annotated[
        Path | None, typer.Option(help="index folder (default: CORSAIR_INDEX_DIR or the demo)")
    ] = None,
    host: Annotated[str, typer.Option()] = "127.0.0.1",
    port: Annotated[int, typer.Option()] = 8000,
    log_level: Annotated[str, typer.Option()] = "info",
    workers: Annotated[
        int, typer.Option(envvar="CORSAIR_WORKERS", min=1, help="uvicorn worker processes")
    ] = 1,
) -> None:
    """Serve POST /retrieve, POST /register and GET /health over HTTP."""
    import os

    import uvicorn

    from service.api.main import create_app
    from service.pipeline import Pipeline

    logging.basicConfig(level=log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    settings = settings_from(index_dir=index)
    # Load before binding the port: a missing or mismatched index fails here, with its message.
    pipeline = Pipeline.from_settings(settings)
    # corsair.access logs one line per request (with its id); uvicorn's own would repeat it.
    options: dict[str, Any] = {
        "host": host, "port": port, "log_level": log_level, "access_log": False
    }  # fmt: skip
    if workers == 1:
        uvicorn.run(create_app(settings, pipeline=pipeline), **options)
        return
    # Several processes cannot share the loaded pipeline: each worker builds its own app from
    # the environment and keeps in step with the others through the index reload polling.
    del pipeline
    os.environ["CORSAIR_INDEX_DIR"] = str(settings.index_dir)
    uvicorn.run("service.api.main:create_app", factory=True, workers=workers, **options)


CATALOG_HELP = "index folder or postgresql:// URL"


def catalog_errors(command):
    """A database that cannot be reached, or refuses, is a user error too (one line, exit 1)."""

    @functools.wraps(command)
    def run(*args, **kwargs):
        import psycopg

        from index.store import CatalogUnavailable

        try:
            return command(*args, **kwargs)
        except (psycopg.Error, CatalogUnavailable) as exc:
            raise ValueError(f"the catalog database: {exc}".strip()) from None

    return run


def shown(location: str) -> str:
    """A catalog location to print, with a password in a URL masked."""
    return re.sub(r"^(postgres(?:ql)?://[^:/@]+):[^@]*@", r"\1:***@", str(location))


@index_app.command("build")
@user_errors
@catalog_errors
def index_build(
    category: Annotated[str, typer.Option(help="category name, e.g. chair")],
    source: Annotated[Path, typer.Option(help=SOURCE_HELP)],
    out: Annotated[str, typer.Option(help=CATALOG_HELP + "; its other categories are kept")],
    symmetry_classes: Annotated[
        int | None, typer.Option(help="G of Algorithm 1 (default: per category)")
    ] = None,
    mesh_points: Annotated[int, typer.Option(help="points sampled on each mesh")] = 20_000,
) -> None:
    """Add or replace CATEGORY in the catalog OUT (an index folder or a postgresql:// URL), one
    model per file in SOURCE (id = file stem)."""
    from index.store import write_category
    from index.stores import is_postgres
    from service.catalog import build_from_folder
    from service.factories import get_extractors

    logging.basicConfig(level="INFO", format="%(levelname)s %(message)s")
    settings = settings_from()
    g = symmetry_classes_of(settings, category, symmetry_classes)
    extractor = get_extractors(settings).for_category(category)  # the one that will serve it
    data = build_from_folder(source, category, extractor, g, mesh_points)
    if is_postgres(out):
        from index.postgres import connect

        with connect(out) as catalog:  # one transaction; replicas follow it as changes
            catalog.write_categories((data,), clear="named")
    else:
        write_category(Path(out), data)
    typer.echo(
        f"{shown(out)}: category {category!r} now holds {len(data.models)} models (G={g}), "
        f"features {extractor.name}"
    )


@index_app.command("info")
@user_errors
@catalog_errors
def index_info(index: Annotated[str, typer.Argument(help=CATALOG_HELP)]) -> None:
    """Categories, model counts and the feature extractor of a catalog (a folder or a URL)."""
    from index.stores import load_catalog

    for name, cat in load_catalog(_existing(index)).categories.items():
        ex = cat.extractor
        typer.echo(
            f"{name}: {len(cat)} models, G={cat.symmetry_classes}, {ex['name']} v{ex['version']}"
        )


@index_app.command("migrate")
@user_errors
@catalog_errors
def index_migrate(
    src: Annotated[str, typer.Argument(help="the catalog to copy: " + CATALOG_HELP)],
    dst: Annotated[str, typer.Argument(help="where to copy it: " + CATALOG_HELP)],
    replace: Annotated[
        bool, typer.Option("--replace", help="replace a catalog DST already holds")
    ] = False,
    if_empty: Annotated[
        bool, typer.Option("--if-empty", help="copy only into an empty DST; else do nothing")
    ] = False,
) -> None:
    """Copy every category and model of SRC to DST: an index folder to PostgreSQL, or back.

    A DST that holds another catalog is refused unless --replace; one that holds the same
    catalog is left as it is, so running it again changes nothing.

    Example: corsair index migrate .cache/demo-index postgresql://corsair@db:5432/corsair
    """
    from tqdm import tqdm

    from index.migrate import migrate

    with tqdm(desc="copying", unit="model", leave=False) as bar:

        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        copied = migrate(_existing(src), dst, replace=replace, if_empty=if_empty,
                         progress=progress)  # fmt: skip
    what = f"{copied.categories} categories, {copied.models} models"
    if copied.skipped:
        typer.echo(f"{shown(dst)} already holds a catalog: left as it is (--if-empty)")
    elif not copied.written:
        typer.echo(f"{shown(dst)} already holds the same catalog ({what}): nothing written")
    else:
        replaced = f", replacing {copied.removed} models" if copied.removed else ""
        typer.echo(f"copied {what} from {shown(src)} to {shown(dst)}{replaced}")


def _existing(location: str) -> str:
    """location, checked to be a catalog folder when it is not a URL (FileNotFoundError)."""
    from index.store import read_manifest
    from index.stores import is_postgres

    if not is_postgres(location):
        read_manifest(Path(location))
    return location


@app.command()
@user_errors
def config() -> None:
    """Print the effective settings (defaults overridden by CORSAIR_* variables) as JSON, with
    secrets such as the API key masked.

    Example: CORSAIR_LIMITS__MAX_CONCURRENT=4 corsair config
    """
    import json

    # SecretStr fields dump as "**********" in JSON mode.
    typer.echo(json.dumps(settings_from().model_dump(mode="json"), indent=2))


_registered = False


def command_line() -> typer.Typer:
    """The whole `corsair` command: the service's commands and those of every installed part
    (each entry point of PLUGIN_GROUP is a function `register(app, index_app)` that adds its
    commands to the two groups)."""
    global _registered
    if not _registered:
        _registered = True
        for entry in sorted(entry_points(group=PLUGIN_GROUP), key=lambda e: e.name):
            try:
                register = entry.load()
            except ImportError as exc:  # the part is declared, but not importable here
                logging.getLogger(__name__).debug("commands of %s: %s", entry.name, exc)
                continue
            register(app, index_app)
    return app


def main() -> None:
    command_line()()
