"""The client's command line: `corsair-client retrieve|register|scan|models ...` talks to a
running server through the SDK. It needs this package alone (no service, torch or Open3D); where
the service is installed too, the same commands are also `corsair retrieve|register|scan|models`.

Examples:
    corsair-client retrieve scan.ply --category chair --url http://robot-server:8000
    corsair-client register scan.ply --category chair --up 0,0,1 --seed 0
    corsair-client register scan.ply --category chair --scale estimate --scale-range 0.5 2
    corsair-client scan demo.npy --category chair --partial --seed 3
    corsair-client models add my-chair.obj --cad-id my-chair --category chair
"""

import functools
import json
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from corsair_client._base import Scale
from corsair_client._client import CorsairClient
from corsair_client._errors import CorsairError

app = typer.Typer(
    help="Retrieve and register point clouds, and manage the CAD library, on a corsair server.",
    no_args_is_help=True,
)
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
ScaleOption = Annotated[
    Scale | None,
    typer.Option(
        help="fixed: the CAD model at its catalog size (s = 1, the server's default); "
        "estimate: its size s in the query too"
    ),
]
ScaleRange = Annotated[
    tuple[float, float] | None,
    typer.Option(metavar="LO HI", help="with --scale estimate: the prior on s (default 0.5 2)"),
]
DEFAULT_URL = "http://127.0.0.1:8000"
CLI_DEADLINE_S = 10.0


def _client_errors(command):
    """Report what a user can fix (an error answer, no server, a bad file or option) as one
    line on stderr, exit code 1."""

    @functools.wraps(command)
    def run(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except (CorsairError, FileNotFoundError, ValueError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from None

    return run


def _connect(url: str, api_key: str | None) -> CorsairClient:
    # A person at a terminal waits less than a robot: retries stop after CLI_DEADLINE_S.
    return CorsairClient(base_url=url, api_key=api_key or None, deadline=CLI_DEADLINE_S)


def _chosen(out) -> None:
    """On stderr, how the server chose the category when the command named none."""
    c = out.category_choice
    if c is not None:
        other = (
            "" if c.runner_up is None else f"; runner-up {c.runner_up} {c.runner_up_chamfer:.4f}"
        )
        typer.echo(f"category {out.category} (chamfer {c.chamfer:.4f}{other})", err=True)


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
    category: Annotated[
        str | None, typer.Option(help="CAD category, e.g. chair (default: the best-fitting)")
    ] = None,
    k: Annotated[int | None, typer.Option(help="how many models (server default 5)")] = None,
    up: Annotated[str | None, typer.Option(help="gravity-up in the query frame: x,y,z")] = None,
    scale: ScaleOption = None,
    scale_range: ScaleRange = None,
    url: Url = DEFAULT_URL,
    api_key: ApiKeyOption = None,
    as_json: AsJson = False,
) -> None:
    """The CAD models of a server most similar to the cloud in FILE, best first.

    Example: corsair retrieve scan.ply --category chair --url http://robot-server:8000
    """
    with _connect(url, api_key) as client:
        out = client.retrieve(
            file, category, k=k, up=_parse_up(up), scale=scale, scale_range=scale_range
        )
    if as_json:
        typer.echo(out.model_dump_json(indent=2))
        return
    rows = [
        [i, h.cad_id, f"{h.distance:.4f}", "-" if h.chamfer is None else f"{h.chamfer:.4f}"]
        for i, h in enumerate(out.results, 1)
    ]
    headers = ["rank", "cad_id", "distance", "chamfer"]
    # A scale column only when the server estimated sizes: the rigid table stays as it was.
    if any(h.scale is not None for h in out.results):
        headers.append("scale")
        for row, h in zip(rows, out.results, strict=True):
            row.append("-" if h.scale is None else f"{h.scale:.4f}")
    _table(headers, rows)
    _chosen(out)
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
    category: Annotated[
        str | None, typer.Option(help="CAD category, e.g. chair (default: the best-fitting)")
    ] = None,
    cad_id: Annotated[
        str | None, typer.Option(help="register this model (default: retrieve)")
    ] = None,
    top_k: Annotated[int | None, typer.Option(help="register the top_k retrieved models")] = None,
    seed: Annotated[int | None, typer.Option(help="RANSAC seed, for a repeatable pose")] = None,
    up: Annotated[str | None, typer.Option(help="gravity-up in the query frame: x,y,z")] = None,
    scale: ScaleOption = None,
    scale_range: ScaleRange = None,
    url: Url = DEFAULT_URL,
    api_key: ApiKeyOption = None,
    as_json: AsJson = False,
) -> None:
    """Retrieve and register the cloud in FILE on a server: the CAD model's pose in the
    query frame, query ≈ s * R @ cad_point + p (s = 1 unless --scale estimate).

    Example: corsair register scan.ply --category chair --up 0,0,1 --seed 0
    """
    with _connect(url, api_key) as client:
        out = client.register(
            file, category, cad_id=cad_id, top_k=top_k, seed=seed, up=_parse_up(up),
            scale=scale, scale_range=scale_range,
        )  # fmt: skip
    if as_json:
        typer.echo(out.model_dump_json(indent=2))
        return

    def fmt(a) -> str:
        return np.array2string(a, precision=4, suppress_small=True).replace("\n", "\n" + " " * 9)

    rows = [
        ["category", out.category],
        ["cad_id", out.cad_id],
        ["status", out.status.value + (f" ({out.reason})" if out.reason else "")],
        ["scd", "-" if out.scd is None else f"{out.scd:.5f}"],
        ["inliers", f"{out.n_inliers} of {out.n_correspondences}"],
    ]
    if out.R is not None and out.p is not None:
        rows += [["R", fmt(out.R)], ["p", fmt(out.p)], ["s", f"{out.s:.4f}"]]
    if out.other_poses:  # the next-best distinct poses; --json has their R, p and s
        scds = ", ".join(f"{h.scd:.5f}" for h in out.other_poses)
        rows.append(["others", f"{len(out.other_poses)} more poses, scd {scds} (--json: R, p, s)"])
    for name, value in rows:
        typer.echo(f"{name:<8} {value}")
    _chosen(out)
    _warn(out.warnings)


@app.command()
@_client_errors
def scan(
    out: Annotated[Path, typer.Argument(help="the .npy file to write the scan to")],
    category: Annotated[
        str | None, typer.Option(help="scan a model of this category (default: drawn)")
    ] = None,
    cad_id: Annotated[str | None, typer.Option(help="scan this model (default: drawn)")] = None,
    partial: Annotated[
        bool, typer.Option("--partial", help="only the side seen from a random viewpoint")
    ] = False,
    seed: Annotated[int, typer.Option(help="one seed, one scan")] = 0,
    n_points: Annotated[int | None, typer.Option(help="at most this many (default 5000)")] = None,
    url: Url = DEFAULT_URL,
    api_key: ApiKeyOption = None,
) -> None:
    """Write a demo scan to OUT: a catalog model of the server under a random pose, as a sensor
    would see it. Prints the true pose as JSON (scan ≈ R @ cad_point + p), for register to
    recover.

    Example: corsair scan demo.npy --category chair --partial --seed 3
    """
    if out.suffix != ".npy":
        raise ValueError(f"scan writes a .npy file; got {out}")  # np.save would append .npy
    with _connect(url, api_key) as client:
        got = client.demo_scan(
            category=category, cad_id=cad_id, partial=partial, seed=seed, n_points=n_points
        )
    np.save(out, got.points)
    pose = {
        "cad_id": got.cad_id,
        "category": got.category,
        "partial": got.partial,
        "seed": got.seed,
        "n_points": len(got.points),
        "R": got.R.tolist(),
        "p": got.p.tolist(),
    }
    typer.echo(json.dumps(pose, indent=2))
    # stderr, so that stdout stays one JSON document
    typer.echo(f"try: corsair-client register {out} --category {got.category}", err=True)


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
    version = "" if out.version is None else f", version {out.version}"
    typer.echo(f"{out.result} {out.category}/{out.cad_id}: {out.n_points} points{version}{new}")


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


def register_commands(app: typer.Typer, index_app: typer.Typer) -> None:
    """Add the client's commands to `corsair` (its entry point in this package's pyproject)."""
    app.command()(retrieve)
    app.command()(register)
    app.command()(scan)
    app.add_typer(models_app, name="models")


def main() -> None:
    app()
