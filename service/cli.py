"""The `corsair` command. Heavy imports live inside the commands so that `--help` is instant.

Examples:
    corsair index demo --out .cache/demo-index
    corsair index build --category chair --source ~/cad/chairs --out my-index
    corsair serve --index my-index --host 127.0.0.1 --port 8000
    corsair export --random-init --out .cache/untrained.onnx
"""

import functools
import logging
from pathlib import Path
from typing import Annotated, Any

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
    settings = _settings(index_dir=index)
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
    global_feature: Annotated[
        str, typer.Option(help="embedding (the head's g^X) or shape-distribution (classical)")
    ] = "embedding",
) -> None:
    """Export the encoder to ONNX for the learned feature backend (needs the train extra).

    Example: corsair export --checkpoint runs/best.pt --out model/artifacts/chair.onnx
    (model/artifacts/<category>.onnx serves that category by default).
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
        manifest = exporter.export_checkpoint(checkpoint, out, global_feature)
    else:
        manifest = exporter.export_random_init(out, architecture, voxel_size, seed=seed)
    arch, trained = manifest["architecture"], "trained" if manifest["trained"] else "UNTRAINED"
    typer.echo(f"{out}: {arch['name']}, {arch['parameters']:,} parameters, {trained}")


@app.command()
@_user_errors
def train(
    out: Annotated[Path, typer.Option(help="run folder: checkpoints, metrics.jsonl, config")],
    category: Annotated[str | None, typer.Option(help="chair or table (overrides config)")] = None,
    config: Annotated[
        Path | None, typer.Option(help="TrainConfig as JSON or YAML (model/train/config.py)")
    ] = None,
    resume: Annotated[bool, typer.Option(help="continue from OUT's latest checkpoint")] = False,
    steps: Annotated[int | None, typer.Option(min=1, help="train until this step")] = None,
    data: Annotated[
        str | None, typer.Option(help="PC15k folder of real shapes; 'none' for generated only")
    ] = None,
) -> None:
    """Train the CORSAIR encoder (needs the train extra); resumable, see model/README.md.

    Example: corsair train --category chair --out .cache/train/chair --steps 20000
    """
    try:
        from model.train.config import load_config
        from model.train.loop import train as run_training
    except ImportError as exc:
        raise ValueError(f"train needs torch: pip install -e '.[train]' ({exc})") from None

    logging.basicConfig(level="INFO", format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cfg = load_config(config, category=category)
    if data is not None:
        real = None if data == "none" else data
        cfg = cfg.model_copy(update={"data": cfg.data.model_copy(update={"real_path": real})})
    result = run_training(cfg, out, resume=resume, steps=steps)
    typer.echo(f"{result.checkpoint}: step {result.step}")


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
    from service.factories import get_extractors

    logging.basicConfig(level="INFO", format="%(levelname)s %(message)s")
    settings = _settings()
    g = _symmetry_classes(settings, category, symmetry_classes)
    extractor = get_extractors(settings).for_category(category)  # the one that will serve it
    data = build_from_folder(source, category, extractor, g, mesh_points)
    write_category(out, data)
    typer.echo(
        f"{out}: category {category!r} now holds {len(data.models)} models (G={g}), "
        f"features {extractor.name}"
    )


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
    from service.factories import get_extractors

    settings = _settings()
    extractors = get_extractors(settings)
    for category in CATEGORIES:
        g = _symmetry_classes(settings, category, None)
        extractor = extractors.for_category(category)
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


# Client commands: talk to a running server through the Python SDK (clients/python).
models_app = typer.Typer(
    help="List, add and delete the CAD models of a server.", no_args_is_help=True
)
app.add_typer(models_app, name="models")

Url = Annotated[str, typer.Option(envvar="CORSAIR_BASE_URL", help="the server")]
ApiKeyOption = Annotated[
    str | None, typer.Option(envvar="CORSAIR_API_KEY", help="X-API-Key, for writes")
]
AsJson = Annotated[bool, typer.Option("--json", help="print the answer as JSON")]
CloudFile = Annotated[Path, typer.Argument(help="point cloud or mesh (.npy .ply .pcd .xyz .obj)")]
DEFAULT_URL = "http://127.0.0.1:8000"


def _client_errors(command):
    """As _user_errors, for the SDK's errors too (an error answer, no server)."""

    @functools.wraps(command)
    def run(*args, **kwargs):
        try:
            from corsair_client import CorsairError as ClientError
        except ImportError:
            raise ValueError(
                "client commands need the SDK: pip install -e clients/python"
            ) from None
        try:
            return command(*args, **kwargs)
        except ClientError as exc:
            raise ValueError(str(exc)) from None

    return _user_errors(run)


def _connect(url: str, api_key: str | None):
    from corsair_client import CorsairClient

    return CorsairClient(base_url=url, api_key=api_key or None)


def _table(headers: list[str], rows: list[list]) -> None:
    cells = [headers] + [[str(c) for c in row] for row in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(headers))]
    for row in cells:
        typer.echo("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())


def _warn(warnings: list[str]) -> None:
    for w in warnings:
        typer.echo(f"warning: {w}", err=True)


@app.command()
@_client_errors
def retrieve(
    file: CloudFile,
    category: Annotated[str, typer.Option(help="CAD category, e.g. chair")],
    k: Annotated[int | None, typer.Option(help="how many models (server default 5)")] = None,
    up: Annotated[str | None, typer.Option(help="gravity-up in the query frame: x,y,z")] = None,
    url: Url = DEFAULT_URL,
    api_key: ApiKeyOption = None,
    as_json: AsJson = False,
) -> None:
    """The CAD models of a server most similar to the cloud in FILE, best first.

    Example: corsair retrieve scan.ply --category chair --url http://robot-server:8000
    """
    with _connect(url, api_key) as client:
        out = client.retrieve(file, category, k=k, up=_parse_up(up))
    if as_json:
        typer.echo(out.model_dump_json(indent=2))
        return
    rows = [
        [i, h.cad_id, f"{h.distance:.4f}", "-" if h.chamfer is None else f"{h.chamfer:.4f}"]
        for i, h in enumerate(out.results, 1)
    ]
    _table(["rank", "cad_id", "distance", "chamfer"], rows)
    _warn(out.warnings)


def _parse_up(up: str | None) -> list[float] | None:
    if up is None:
        return None
    values = [float(v) for v in up.split(",")]
    if len(values) != 3:
        raise ValueError(f"--up takes x,y,z; got {up!r}")
    return values


@app.command()
@_client_errors
def register(
    file: CloudFile,
    category: Annotated[str, typer.Option(help="CAD category, e.g. chair")],
    cad_id: Annotated[
        str | None, typer.Option(help="register this model (default: retrieve)")
    ] = None,
    top_k: Annotated[int | None, typer.Option(help="register the top_k retrieved models")] = None,
    seed: Annotated[int | None, typer.Option(help="RANSAC seed, for a repeatable pose")] = None,
    up: Annotated[str | None, typer.Option(help="gravity-up in the query frame: x,y,z")] = None,
    url: Url = DEFAULT_URL,
    api_key: ApiKeyOption = None,
    as_json: AsJson = False,
) -> None:
    """Retrieve and register the cloud in FILE on a server: the CAD model's pose in the
    query frame, query ≈ R @ cad_point + p.

    Example: corsair register scan.ply --category chair --up 0,0,1 --seed 0
    """
    import numpy as np

    with _connect(url, api_key) as client:
        out = client.register(
            file, category, cad_id=cad_id, top_k=top_k, seed=seed, up=_parse_up(up)
        )
    if as_json:
        typer.echo(out.model_dump_json(indent=2))
        return

    def fmt(a) -> str:
        return np.array2string(a, precision=4, suppress_small=True).replace("\n", "\n" + " " * 9)

    rows = [
        ["cad_id", out.cad_id],
        ["status", out.status.value + (f" ({out.reason})" if out.reason else "")],
        ["scd", "-" if out.scd is None else f"{out.scd:.5f}"],
        ["inliers", f"{out.n_inliers} of {out.n_correspondences}"],
    ]
    if out.R is not None and out.p is not None:
        rows += [["R", fmt(out.R)], ["p", fmt(out.p)]]
    if out.other_poses:  # the next-best distinct poses; --json has their R and p
        scds = ", ".join(f"{h.scd:.5f}" for h in out.other_poses)
        rows.append(["others", f"{len(out.other_poses)} more poses, scd {scds} (--json: R, p)"])
    for name, value in rows:
        typer.echo(f"{name:<8} {value}")
    _warn(out.warnings)


@models_app.command("list")
@_client_errors
def models_list(
    category: Annotated[str | None, typer.Option(help="only this category")] = None,
    offset: Annotated[int, typer.Option()] = 0,
    limit: Annotated[int, typer.Option(help="at most 1000")] = 100,
    url: Url = DEFAULT_URL,
    api_key: ApiKeyOption = None,
    as_json: AsJson = False,
) -> None:
    """One page of a server's CAD library, ordered by category, then cad_id."""
    with _connect(url, api_key) as client:
        page = client.list_models(category, offset=offset, limit=limit)
    if as_json:
        typer.echo(page.model_dump_json(indent=2))
        return
    rows = [
        [m.category, m.cad_id, m.n_points, m.symmetry_classes or "-", m.source] for m in page.models
    ]
    _table(["category", "cad_id", "points", "G", "source"], rows)
    typer.echo(f"{len(page.models)} of {page.total} models (offset {page.offset})")


@models_app.command("add")
@_client_errors
def models_add(
    file: CloudFile,
    cad_id: Annotated[str, typer.Option(help="the model's id within its category")],
    category: Annotated[str, typer.Option(help="created if new")],
    symmetry_classes: Annotated[int | None, typer.Option(help="the model's own G")] = None,
    url: Url = DEFAULT_URL,
    api_key: ApiKeyOption = None,
    as_json: AsJson = False,
) -> None:
    """Upload FILE (mesh or point cloud) as CAD model CAD_ID; replaces a model of that id.

    Example: corsair models add my-chair.obj --cad-id my-chair --category chair
    """
    with _connect(url, api_key) as client:
        out = client.add_model(file, cad_id, category, symmetry_classes=symmetry_classes)
    if as_json:
        typer.echo(out.model_dump_json(indent=2))
        return
    new = " (new category)" if out.category_created else ""
    typer.echo(f"{out.result} {out.category}/{out.cad_id}: {out.n_points} points{new}")


@models_app.command("delete")
@_client_errors
def models_delete(
    cad_id: Annotated[str, typer.Argument(help="the model to remove")],
    category: Annotated[str | None, typer.Option(help="needed when the id is in several")] = None,
    url: Url = DEFAULT_URL,
    api_key: ApiKeyOption = None,
) -> None:
    """Remove a CAD model from a server (the last of a category takes the category along)."""
    with _connect(url, api_key) as client:
        client.delete_model(cad_id, category=category)
    typer.echo(f"deleted {cad_id}")


@app.command("eval")
@_user_errors
def evaluate(
    data: Annotated[
        str | None,
        typer.Option(
            help="folder of category folders of shapes (.npy ...); 'generated' for model/shapes "
            "(default: ../shared/data/shapenet_pc15k when present, else generated)"
        ),
    ] = None,
    out: Annotated[Path, typer.Option(help="report folder")] = Path(".cache/eval"),
    queries: Annotated[int, typer.Option(help="held-out queries per category")] = 20,
    database: Annotated[int, typer.Option(help="database models per category")] = 50,
    draws: Annotated[int, typer.Option(help="random poses (and views) per query")] = 1,
    seed: Annotated[int, typer.Option()] = 0,
    methods: Annotated[
        str, typer.Option(help="comma-separated: open3d, nosym, sym, sym-icp")
    ] = "open3d,nosym,sym,sym-icp",
    cache: Annotated[bool, typer.Option(help="reuse OUT/index when it matches")] = False,
    gravity: Annotated[
        bool, typer.Option(help="give ours each query's true up direction (4-DoF search)")
    ] = False,
    symmetry: Annotated[
        str,
        typer.Option(
            help="real shapes' rotations about up, which the RRE forgives: 'detected' per shape "
            "or 'assumed' per category (chairs none, tables a half turn)"
        ),
    ] = "detected",
) -> None:
    """Reproduce the paper's Tables I-III and Fig. 5 on held-out shapes: report.md, results.json
    and PNGs in OUT (docs/evaluation.md defines every number).

    Example: corsair eval --data ../shared/data/shapenet_pc15k --queries 20 --out .cache/eval
    """
    from service.eval import run
    from service.eval.data import default_data
    from service.malloc import keep_freed_memory

    logging.basicConfig(level="INFO", format="%(levelname)s %(message)s")
    keep_freed_memory()  # as the service does: its timings are the service's
    folder = default_data() if data is None else None if data == "generated" else Path(data)
    keys = tuple(m.strip() for m in methods.split(",") if m.strip())
    run(
        folder, out, queries=queries, database=database, draws=draws, seed=seed, methods=keys,
        cache=cache, gravity=gravity, symmetry=symmetry,
    )  # fmt: skip
    typer.echo(f"{out / 'report.md'}: data {folder or 'generated'}, methods {', '.join(keys)}")
