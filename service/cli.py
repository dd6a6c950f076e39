"""The `corsair` command. Heavy imports live inside the commands so that `--help` is instant.

Examples:
    corsair index demo --out .cache/demo-index
    corsair index build --category chair --source ~/cad/chairs --out my-index
    corsair serve --index my-index --host 127.0.0.1 --port 8000
    corsair export --random-init --out model/artifacts/untrained.onnx
"""

import functools
import logging
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(
    help="CAD retrieval and symmetry-aided registration (CORSAIR).", no_args_is_help=True
)
index_app = typer.Typer(help="Build and inspect CAD indexes.", no_args_is_help=True)
app.add_typer(index_app, name="index")

IndexDir = Annotated[Path, typer.Option(help="index folder")]
SOURCE_HELP = "folder of CAD files (.obj .off .stl .ply .pcd .npy .xyz .pts), one model each"


def _user_errors(command):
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


def _settings(**overrides):
    from service.settings import Settings

    return Settings(**{k: v for k, v in overrides.items() if v is not None})


def _symmetry_classes(settings, category: str, override: int | None) -> int:
    m = settings.matching
    return override or m.symmetry_classes.get(category, m.default_symmetry_classes)


@app.command()
@_user_errors
def serve(
    index: Annotated[
        Path | None, typer.Option(help="index folder (default: CORSAIR_INDEX_DIR or the demo)")
    ] = None,
    host: Annotated[str, typer.Option()] = "127.0.0.1",
    port: Annotated[int, typer.Option()] = 8000,
    log_level: Annotated[str, typer.Option()] = "info",
) -> None:
    """Serve POST /retrieve, POST /register and GET /health over HTTP."""
    import uvicorn

    from service.api.main import create_app
    from service.pipeline import Pipeline

    logging.basicConfig(level=log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    settings = _settings(index_dir=index)
    # Load before binding the port: a missing or mismatched index fails here, with its message.
    pipeline = Pipeline.from_settings(settings)
    app = create_app(settings, pipeline=pipeline)
    # corsair.access logs one line per request (with its id); uvicorn's own would repeat it.
    uvicorn.run(app, host=host, port=port, log_level=log_level, access_log=False)


@app.command()
@_user_errors
def export(
    out: Annotated[Path, typer.Option(help="the .onnx to write; NAME.manifest.json goes beside")],
    checkpoint: Annotated[
        Path | None, typer.Option(help="encoder checkpoint (model/encoder/checkpoint.py)")
    ] = None,
    random_init: Annotated[
        bool, typer.Option(help="export an UNTRAINED random model, to exercise the serving path")
    ] = False,
    architecture: Annotated[str, typer.Option(help="with --random-init")] = "resunet",
    voxel_size: Annotated[float, typer.Option(help="with --random-init, input units")] = 0.03,
    seed: Annotated[int, typer.Option(help="with --random-init")] = 0,
) -> None:
    """Export the encoder to ONNX for the learned feature backend (needs the train extra).

    Example: corsair export --checkpoint runs/best.pt --out model/artifacts/resunet.onnx
    """
    if (checkpoint is None) == (not random_init):
        raise ValueError("give exactly one of --checkpoint CKPT and --random-init")
    try:
        from model.encoder import export as exporter
    except ImportError as exc:
        raise ValueError(
            f"export needs torch and onnx: pip install -e '.[train]' ({exc})"
        ) from None

    if checkpoint is not None:
        manifest = exporter.export_checkpoint(checkpoint, out)
    else:
        manifest = exporter.export_random_init(out, architecture, voxel_size, seed=seed)
    arch, trained = manifest["architecture"], "trained" if manifest["trained"] else "UNTRAINED"
    typer.echo(f"{out}: {arch['name']}, {arch['parameters']:,} parameters, {trained}")


@index_app.command("build")
@_user_errors
def index_build(
    category: Annotated[str, typer.Option(help="category name, e.g. chair")],
    source: Annotated[Path, typer.Option(help=SOURCE_HELP)],
    out: Annotated[Path, typer.Option(help="index folder; its other categories are kept")],
    symmetry_classes: Annotated[
        int | None, typer.Option(help="G of Algorithm 1 (default: per category)")
    ] = None,
    mesh_points: Annotated[int, typer.Option(help="points sampled on each mesh")] = 20_000,
) -> None:
    """Add or replace CATEGORY in the index OUT, one model per file in SOURCE (id = file stem)."""
    from index.store import write_category
    from service.catalog import build_from_folder
    from service.factories import get_extractor

    logging.basicConfig(level="INFO", format="%(levelname)s %(message)s")
    settings = _settings()
    g = _symmetry_classes(settings, category, symmetry_classes)
    data = build_from_folder(source, category, get_extractor(settings), g, mesh_points)
    write_category(out, data)
    typer.echo(f"{out}: category {category!r} now holds {len(data.models)} models (G={g})")


@index_app.command("demo")
@_user_errors
def index_demo(
    out: IndexDir = Path(".cache/demo-index"),
    per_category: Annotated[int, typer.Option(help="generated models per category")] = 150,
    seed: Annotated[int, typer.Option(help="seed of the first generated shape")] = 0,
) -> None:
    """Write the demo catalog: generated chairs and tables (model/shapes)."""
    from index.store import write_category
    from model.shapes import CATEGORIES
    from service.catalog import build_generated
    from service.factories import get_extractor

    settings = _settings()
    extractor = get_extractor(settings)
    for category in CATEGORIES:
        g = _symmetry_classes(settings, category, None)
        write_category(out, build_generated(category, per_category, extractor, g, seed))
    typer.echo(f"{out}: demo catalog, {per_category} models per category {CATEGORIES}")


@index_app.command("info")
@_user_errors
def index_info(index: Annotated[Path, typer.Argument(help="index folder")]) -> None:
    """Categories, model counts and the feature extractor of an index."""
    from index.store import CadIndex

    for name, cat in CadIndex.load(index).categories.items():
        ex = cat.extractor
        typer.echo(
            f"{name}: {len(cat)} models, G={cat.symmetry_classes}, {ex['name']} v{ex['version']}"
        )


@app.command()
@_user_errors
def config() -> None:
    """Print the effective settings (defaults overridden by CORSAIR_* variables) as JSON, with
    secrets such as the API key masked.

    Example: CORSAIR_LIMITS__MAX_CONCURRENT=4 corsair config
    """
    import json

    # SecretStr fields dump as "**********" in JSON mode.
    typer.echo(json.dumps(_settings().model_dump(mode="json"), indent=2))
