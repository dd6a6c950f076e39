"""The pictures of `corsair eval` (matplotlib, Agg backend): the RRE cumulative distribution as
in the paper's Fig. 5, and rendered alignments, the query in one colour and the posed CAD model in
another."""

from pathlib import Path

import numpy as np

from bench.eval.tables import GT_SIMILAR, RANDOM_POSITIVE, TOP1

COLOURS = {
    "open3d": "tab:gray",
    "open3d-icp": "tab:brown",
    "fgr": "tab:olive",
    "fgr-icp": "tab:cyan",
    "nosym": "tab:blue",
    "sym": "tab:red",
    "sym-icp": "tab:purple",
}
QUERY_COLOUR, CAD_COLOUR = "tab:orange", "tab:green"
RENDER_POINTS = 1_500


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _categories(result: dict) -> list[str]:
    return sorted({r["category"] for r in result["table1"]})


def plot_rre_cdf(path: Path, result: dict) -> Path:
    """Fraction of cases with (symmetry-aware) RRE <= x, per method: Table I, and Table II with
    the top-1 model (solid) and the GT model (dotted), as in the paper's Fig. 5."""
    plt = _pyplot()
    cats, labels = _categories(result), result["config"]["labels"]
    fig, axes = plt.subplots(2, len(cats), figsize=(5 * len(cats), 8), squeeze=False)
    grid = np.linspace(0, 180, 361)
    for col, cat in enumerate(cats):
        for row, (table, roles) in enumerate(
            (("I", [RANDOM_POSITIVE]), ("II", [TOP1, GT_SIMILAR]))
        ):
            ax = axes[row, col]
            for key, label in labels.items():
                for role in roles:
                    errs = np.array(
                        [
                            np.inf if r["rre_deg"] is None else r["rre_deg"]
                            for r in result["records"]
                            if r["method"] == key
                            and r["table"] == table
                            and r["category"] == cat
                            and r["cad_role"] == role
                        ]
                    )
                    if len(errs):
                        style = ":" if role == GT_SIMILAR else "-"
                        ax.plot(
                            grid,
                            (errs[:, None] <= grid).mean(0),
                            style,
                            color=COLOURS.get(key),
                            label=f"{label} ({role})",
                        )
            ax.set(
                title=f"Table {table}: {cat}",
                xlabel="RRE (deg, up to symmetry)",
                ylabel="fraction <= RRE",
                xlim=(0, 180),
                ylim=(0, 1),
            )
            ax.grid(alpha=0.3)
            ax.legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_alignment(
    path: Path, case, poses: dict, errors: dict, cad_points: dict, result: dict
) -> Path:
    """One panel per method: the query (orange) and the posed CAD model (green), with the
    symmetry-aware RRE in degrees (errors, None for a failure)."""
    plt = _pyplot()
    labels, rng = result["config"]["labels"], np.random.default_rng(0)
    fig = plt.figure(figsize=(4 * len(poses), 4.2))
    query = _thin(case.points, rng)
    for i, (key, pose) in enumerate(poses.items()):
        ax = fig.add_subplot(1, len(poses), i + 1, projection="3d")
        ax.scatter(*query.T, s=1, c=QUERY_COLOUR, label="query")
        if pose.found:
            cad = (
                _thin(cad_points[case.category, pose.cad_id], rng) @ pose.rotation.T
                + pose.translation
            )
            ax.scatter(*cad.T, s=1, c=CAD_COLOUR, label=f"CAD {pose.cad_id}")
        err = "failed" if errors[key] is None else f"RRE {errors[key]:.1f}°"
        ax.set_title(f"{labels[key]}\n{err}", fontsize=8)
        ax.set_axis_off()
        ax.legend(fontsize=6, loc="upper left")
    fig.suptitle(
        f"{case.category} {case.query_id}: partial view, top-1 retrieved model", fontsize=9
    )
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _thin(xyz: np.ndarray, rng) -> np.ndarray:
    return (
        xyz
        if len(xyz) <= RENDER_POINTS
        else xyz[rng.choice(len(xyz), RENDER_POINTS, replace=False)]
    )
