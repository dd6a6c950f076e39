import json

import numpy as np
from typer.testing import CliRunner

from model.shapes import generate, write_obj
from service.cli import command_line
from service.pipeline import Pipeline
from service.settings import Settings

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


def test_index_build_and_info_take_a_database_url(tmp_path, db_url):
    source = _cad_folder(tmp_path / "cad")
    args = ["index", "build", "--source", str(source), "--out", db_url, "--category"]
    r = runner.invoke(app, [*args, "chair"])
    assert r.exit_code == 0, r.output
    assert "category 'chair' now holds 4 models (G=2)" in r.output
    tables = tmp_path / "tables"
    tables.mkdir()
    np.save(tables / "t.npy", generate("table", 0).sample(3000))
    r = runner.invoke(app, ["index", "build", "--source", str(tables), "--out", db_url,
                            "--category", "table"])  # fmt: skip
    assert r.exit_code == 0, r.output
    # A rebuild replaces the category (here with a table's files), keeping the others.
    assert runner.invoke(app, [*args[:3], str(tables), *args[4:], "chair"]).exit_code == 0
    info = runner.invoke(app, ["index", "info", db_url])
    assert info.exit_code == 0, info.output
    assert "chair: 1 models, G=2, classical-fpfh v1" in info.output
    assert "table: 1 models, G=4, classical-fpfh v1" in info.output


def test_index_migrate_copies_a_folder_to_a_database_and_back(small_index, db_url, tmp_path):
    r = runner.invoke(app, ["index", "migrate", str(small_index), db_url])
    assert r.exit_code == 0, r.output
    assert "copied 2 categories, 16 models" in r.output
    again = runner.invoke(app, ["index", "migrate", str(small_index), db_url])
    assert again.exit_code == 0 and "nothing written" in again.output
    assert runner.invoke(app, ["index", "info", db_url]).output == (
        runner.invoke(app, ["index", "info", str(small_index)]).output
    )
    # The same retrieval answer from both stores.
    points = generate("chair", 3).sample(3000, seed=5)
    answers = [
        [
            (h.cad_id, h.distance, h.chamfer)
            for h in Pipeline.from_settings(s).retrieve(points, "chair", 3).hits
        ]
        for s in (Settings(index_dir=small_index), Settings(catalog={"url": db_url}))
    ]
    assert answers[0] == answers[1] and len(answers[0]) == 3
    back = tmp_path / "back"
    r = runner.invoke(app, ["index", "migrate", db_url, str(back)])
    assert r.exit_code == 0 and "copied 2 categories, 16 models" in r.output


def test_index_migrate_refuses_another_catalog_without_replace(small_index, db_url, tmp_path):
    assert runner.invoke(app, ["index", "migrate", str(small_index), db_url]).exit_code == 0
    source, other = _cad_folder(tmp_path / "cad"), tmp_path / "other"
    args = ["index", "build", "--category", "chair", "--source", str(source), "--out", str(other)]
    assert runner.invoke(app, args).exit_code == 0
    r = runner.invoke(app, ["index", "migrate", str(other), db_url])
    assert r.exit_code == 1 and "already holds another catalog (16 models)" in r.output
    r = runner.invoke(app, ["index", "migrate", str(other), db_url, "--if-empty"])
    assert r.exit_code == 0 and "left as it is" in r.output
    r = runner.invoke(app, ["index", "migrate", str(other), db_url, "--replace"])
    assert r.exit_code == 0 and "replacing 16 models" in r.output
    assert runner.invoke(app, ["index", "info", db_url]).output.splitlines() == [
        "chair: 4 models, G=2, classical-fpfh v1"
    ]
    r = runner.invoke(app, ["index", "migrate", str(tmp_path / "nowhere"), db_url])
    assert r.exit_code == 1 and "is not a corsair index" in r.output
