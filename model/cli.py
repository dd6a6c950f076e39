"""The model's commands of `corsair` (service/cli.py gathers them): training and export of the
encoder (the train extra: torch, onnx), and the demo catalog of generated shapes.

Examples:
    corsair index demo --out .cache/demo-index
    corsair train --category chair --out .cache/train/chair --steps 20000
    corsair train --category sofa --source ~/cad/sofas --out .cache/train/sofa --minutes 30
    corsair export --random-init --out .cache/untrained.onnx
"""

import logging
import time
from pathlib import Path
from typing import Annotated

import typer

from service.cli import settings_from, symmetry_classes_of, user_errors


def register(app: typer.Typer, index_app: typer.Typer) -> None:
    """Add the model's commands to `corsair` and `corsair index`."""
    app.command()(export)
    app.command()(train)
    index_app.command("demo")(index_demo)


@user_errors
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


@user_errors
def train(
    out: Annotated[Path, typer.Option(help="run folder: checkpoints, metrics.jsonl, config")],
    category: Annotated[
        str | None, typer.Option(help="chair or table (overrides config); with --source any name")
    ] = None,
    config: Annotated[
        Path | None, typer.Option(help="TrainConfig as JSON or YAML (model/train/config.py)")
    ] = None,
    resume: Annotated[bool, typer.Option(help="continue from OUT's latest checkpoint")] = False,
    steps: Annotated[int | None, typer.Option(min=1, help="train until this step")] = None,
    data: Annotated[
        str | None, typer.Option(help="PC15k folder of real shapes; 'none' for generated only")
    ] = None,
    source: Annotated[
        Path | None,
        typer.Option(
            help="a folder of one category's shape files (.obj .off .stl .ply .pcd .npy .xyz "
            ".pts), in one canonical pose: train on them alone, the last 20% by name held out"
        ),
    ] = None,
    minutes: Annotated[
        float | None,
        typer.Option(
            min=0.1, help="wall-clock budget of the whole command, export included (--source: 30)"
        ),
    ] = None,
) -> None:
    """Train the CORSAIR encoder (needs the train extra); resumable, see model/README.md.

    With --minutes or --source the run has a time budget: it trains until the budget's end
    needs the rest, validates, checkpoints and exports OUT/CATEGORY.onnx (BatchNorm folded,
    with its manifest), then prints how to index and serve the category with it.

    Examples:
        corsair train --category chair --out .cache/train/chair --steps 20000
        corsair train --category sofa --source ~/cad/sofas --out .cache/train/sofa --minutes 30
    """
    started = time.monotonic()  # the budget covers the whole command
    try:
        from model.train.config import load_config
        from model.train.loop import train as run_training
        from model.train.new_category import budget_config, how_to_serve, train_budgeted
        from model.train.plan import Budget
    except ImportError as exc:
        raise ValueError(f"train needs torch: pip install -e '.[train]' ({exc})") from None

    logging.basicConfig(level="INFO", format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if source is not None and data is not None:
        raise ValueError("give one of --source DIR (any category) and --data PC15K")
    if source is None and minutes is None:
        cfg = _with_data(load_config(config, category=category), data)
        result = run_training(cfg, out, resume=resume, steps=steps)
        typer.echo(f"{result.checkpoint}: step {result.step}")
        return
    if resume:
        raise ValueError("a budgeted run (--minutes, --source) starts afresh: no --resume")
    budget = Budget(60 * (minutes or 30), start=started, max_steps=steps)
    cfg = _with_data(budget_config(category, source, config, steps=steps), data)
    made = train_budgeted(cfg, out, budget)
    held = made.split["held_out"]
    typer.echo(
        f"{made.onnx}: {made.category}, step {made.step}, {made.wall_s / 60:.1f} of "
        f"{budget.seconds / 60:g} minutes; {len(held)} held-out shapes ({held[0]} ... {held[-1]})"
    )
    typer.echo(how_to_serve(made.category, made.onnx, source))


def _with_data(cfg, data: str | None):
    """cfg with --data's PC15k folder ('none': generated shapes only), when given."""
    if data is None:
        return cfg
    real = None if data == "none" else data
    return cfg.model_copy(update={"data": cfg.data.model_copy(update={"real_path": real})})


@user_errors
def index_demo(
    out: Annotated[Path, typer.Option(help="index folder")] = Path(".cache/demo-index"),
    per_category: Annotated[int, typer.Option(help="generated models per category")] = 150,
    seed: Annotated[int, typer.Option(help="seed of the first generated shape")] = 0,
) -> None:
    """Write the demo catalog: generated chairs and tables (model/shapes)."""
    from index.store import write_category
    from model.demo import build_generated
    from model.shapes import CATEGORIES
    from service.factories import get_extractors

    settings = settings_from()
    extractors = get_extractors(settings)
    for category in CATEGORIES:
        g = symmetry_classes_of(settings, category, None)
        extractor = extractors.for_category(category)
        write_category(out, build_generated(category, per_category, extractor, g, seed))
    typer.echo(f"{out}: demo catalog, {per_category} models per category {CATEGORIES}")
