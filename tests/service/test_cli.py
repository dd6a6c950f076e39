import json

import numpy as np
from typer.testing import CliRunner

from model.shapes import generate, write_obj
from service.cli import command_line

app = command_line()

runner = CliRunner()


def _cad_folder(folder):
    folder.mkdir()
    for i in range(3):
        np.save(folder / f"npy-chair-{i}.npy", generate("chair", i).sample(3000, seed=i))
    write_obj(generate("chair", 3), folder / "mesh-chair.obj")
    (folder / "broken.ply").write_text("ply\nthis is not a ply file\n")
    (folder / "notes.txt").write_text("ignored: not a point cloud suffix")
    return folder


def test_index_build_adds_every_readable_file_and_keeps_other_categories(tmp_path):
    source, out = _cad_folder(tmp_path / "cad"), tmp_path / "index"
    r = runner.invoke(
        app, ["index", "build", "--category", "chair", "--source", str(source), "--out", str(out)]
    )
    assert r.exit_code == 0, r.output
    assert "category 'chair' now holds 4 models (G=2)" in r.output
    tables = tmp_path / "tables"
    tables.mkdir()
    np.save(tables / "t.npy", generate("table", 0).sample(3000))
    args = ["index", "build", "--category", "table", "--source", str(tables), "--out", str(out)]
    assert runner.invoke(app, args).exit_code == 0
    info = runner.invoke(app, ["index", "info", str(out)])
    assert info.exit_code == 0
    assert "chair: 4 models, G=2, classical-fpfh v1" in info.output
    assert "table: 1 models, G=4, classical-fpfh v1" in info.output


def test_symmetry_classes_can_be_set_at_build_time(tmp_path):
    source, out = _cad_folder(tmp_path / "cad"), tmp_path / "index"
    args = ["index", "build", "--category", "stool", "--source", str(source), "--out", str(out)]
    r = runner.invoke(app, [*args, "--symmetry-classes", "4"])
    assert r.exit_code == 0 and "(G=4)" in r.output


def test_user_errors_are_one_line_and_exit_1(tmp_path):
    missing = tmp_path / "nowhere"
    args = [
        "index",
        "build",
        "--category",
        "chair",
        "--source",
        str(missing),
        "--out",
        str(tmp_path),
    ]
    r = runner.invoke(app, args)
    assert r.exit_code == 1
    assert f"error: {missing} is not a folder" in r.output
    r = runner.invoke(app, ["index", "info", str(tmp_path)])
    assert r.exit_code == 1 and "is not a corsair index" in r.output
    r = runner.invoke(app, ["serve", "--index", str(tmp_path)])
    assert r.exit_code == 1 and "is not a corsair index" in r.output


def test_a_folder_without_readable_models_is_an_error(tmp_path):
    source = tmp_path / "cad"
    source.mkdir()
    (source / "broken.ply").write_text("garbage")
    args = [
        "index",
        "build",
        "--category",
        "chair",
        "--source",
        str(source),
        "--out",
        str(tmp_path / "i"),
    ]
    r = runner.invoke(app, args)
    assert r.exit_code == 1 and "no readable model files" in r.output


def test_index_build_encodes_a_category_with_its_model(tmp_path, chair_model):
    source, out = _cad_folder(tmp_path / "cad"), tmp_path / "index"
    env = {"CORSAIR_FEATURES__MODELS": json.dumps({"chair": str(chair_model)})}
    args = ["index", "build", "--source", str(source), "--out", str(out), "--category"]
    r = runner.invoke(app, [*args, "chair"], env=env)
    assert r.exit_code == 0, r.output
    assert "features learned-resunet-small" in r.output
    r = runner.invoke(app, [*args, "table"], env=env)
    assert r.exit_code == 0 and "features classical-fpfh" in r.output
    info = runner.invoke(app, ["index", "info", str(out)]).output
    assert "chair: 4 models, G=2, learned-resunet-small vuntrained-" in info
    assert "table: 4 models, G=4, classical-fpfh v1" in info
