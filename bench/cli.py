"""The measuring commands of `corsair` (service/cli.py gathers them): the paper's tables, the
service's benchmark and the reliability drills. They need the bench package (bench/pyproject.toml,
which `make setup` installs); the service image has none of them.

Examples:
    corsair eval --data ../shared/data/shapenet_pc15k --queries 20 --out .cache/eval
    corsair bench --index .cache/demo-index --json .cache/bench.json
    corsair drill --requests 2000 --out docs/reliability.json --doc docs/reliability.md
    corsair drill --catalog --doc docs/reliability.md
"""

import logging
import sys
from pathlib import Path
from typing import Annotated

import typer

from service.cli import user_errors

# The benchmark and the drills keep their own argument parsers (python -m bench.run and
# python -m bench.drill take the same arguments); `corsair bench --help` is theirs.
PASS_THROUGH = {"allow_extra_args": True, "ignore_unknown_options": True}


def register(app: typer.Typer, index_app: typer.Typer) -> None:
    """Add the measuring commands to `corsair`."""
    app.command("eval")(evaluate)
    app.command(context_settings=PASS_THROUGH, add_help_option=False)(bench)
    app.command(context_settings=PASS_THROUGH, add_help_option=False)(drill)


def bench(ctx: typer.Context) -> None:
    """HTTP latency and load of a real `corsair serve`, ours against Open3D in process, the
    encoder per query size and the memory per 1,000 models (bench/run.py; --help for options).
    """
    from bench.run import main

    main(ctx.args)


def drill(ctx: typer.Context) -> None:
    """Reliability drills on loopback: load, soak, reload, SIGKILL, SIGTERM and a fleet of 16
    clients; with --catalog, two replicas on one PostgreSQL catalog: concurrent writers, SIGKILL,
    a database restart, a category created twice at once (bench/drill/; --help for options).
    Exits 1 when a drill lost or failed a request."""
    from bench.drill.run import main

    sys.exit(main(ctx.args))


def _with_encoders(folder: Path | None):
    """The settings of the environment, with folder's encoders serving their categories."""
    from service.settings import Settings, shipped_models

    settings = Settings()
    if folder is None:
        return settings
    models = shipped_models(folder)
    if not models:
        raise ValueError(f"{folder} holds no CATEGORY.onnx with its CATEGORY.manifest.json")
    features = settings.features.model_copy(update={"models": models})
    return settings.model_copy(update={"features": features})


@user_errors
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
        str,
        typer.Option(
            help="comma-separated: open3d (FPFH + RANSAC), open3d-icp, fgr, fgr-icp, nosym, "
            "sym, sym-icp"
        ),
    ] = "open3d,open3d-icp,fgr,fgr-icp,nosym,sym,sym-icp",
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
    encoders: Annotated[
        Path | None,
        typer.Option(
            help="a folder of CATEGORY.onnx encoders with their manifests to score instead of "
            "the shipped ones; model/artifacts/split holds those trained without the PC15k "
            "queries (the shipped final fit has seen them)"
        ),
    ] = None,
) -> None:
    """Reproduce the paper's Tables I-III and Fig. 5 on held-out shapes: report.md, results.json
    and PNGs in OUT (docs/evaluation.md defines every number).

    Example: corsair eval --data ../shared/data/shapenet_pc15k --queries 20 --out .cache/eval
    """
    from bench.eval import run
    from bench.eval.data import default_data
    from service.malloc import keep_freed_memory

    logging.basicConfig(level="INFO", format="%(levelname)s %(message)s")
    keep_freed_memory()  # as the service does: its timings are the service's
    folder = default_data() if data is None else None if data == "generated" else Path(data)
    keys = tuple(m.strip() for m in methods.split(",") if m.strip())
    run(
        folder, out, queries=queries, database=database, draws=draws, seed=seed, methods=keys,
        cache=cache, gravity=gravity, symmetry=symmetry, settings=_with_encoders(encoders),
    )  # fmt: skip
    typer.echo(f"{out / 'report.md'}: data {folder or 'generated'}, methods {', '.join(keys)}")
