"""The client's command line (corsair_client/cli.py) against the real in-process server."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from corsair_client.cli import app
from model.shapes import generate

runner = CliRunner()


@pytest.fixture
def query(tmp_path):
    path = tmp_path / "scan.npy"
    np.save(path, generate("chair", 3).sample(3000, seed=11) + [0.3, 0.0, -0.2])
    return path


def _run(server, *args, key=False):
    env = {"CORSAIR_BASE_URL": server.url, "CORSAIR_API_KEY": server.api_key if key else ""}
    return runner.invoke(app, [str(a) for a in args], env=env)


def test_retrieve_prints_a_table_or_json(server, query):
    r = _run(server, "retrieve", query, "--category", "chair", "--k", "2")
    assert r.exit_code == 0, r.output
    lines = r.output.splitlines()
    assert lines[0].split() == ["rank", "cad_id", "distance", "chamfer"] and len(lines) == 3
    assert lines[1].split()[:2] == ["1", "demo-chair-0003"]
    r = _run(server, "retrieve", query, "--category", "chair", "--json", "--url", server.url)
    assert json.loads(r.output)["results"][0]["cad_id"] == "demo-chair-0003"
    r = _run(server, "retrieve", query, "--category", "chair", "--up", "0,0,0")
    assert r.exit_code != 0 and "up must be 3 finite numbers" in r.output


def test_register_prints_the_pose(server, query):
    r = _run(server, "register", query, "--category", "chair", "--seed", "0", "--up", "0,1,0")
    assert r.exit_code == 0, r.output
    assert "cad_id   demo-chair-0003" in r.output and "status   ok" in r.output
    assert "R        [[" in r.output and "p        [" in r.output
    r = _run(server, "register", query, "--category", "chair", "--cad-id", "demo-chair-0003",
             "--json")  # fmt: skip
    body = json.loads(r.output)
    np.testing.assert_allclose(body["p"], [0.3, 0.0, -0.2], atol=0.03)
    assert isinstance(body["other_poses"], list)  # the next-best poses travel in --json too
    assert all(len(h["R"]) == 3 and len(h["p"]) == 3 for h in body["other_poses"])
    bad = _run(server, "register", query, "--category", "chair", "--up", "0,1")
    assert bad.exit_code == 1 and "--up takes x,y,z" in bad.output


def test_register_and_retrieve_estimate_the_scale(server, tmp_path):
    path = tmp_path / "big.npy"
    np.save(path, generate("chair", 3).sample(3000, seed=11) * 1.4 + [0.3, 0.0, -0.2])
    args = ["--category", "chair", "--cad-id", "demo-chair-0003", "--seed", "0"]
    r = _run(server, "register", path, *args, "--scale", "estimate")
    assert r.exit_code == 0, r.output
    (line,) = [row for row in r.output.splitlines() if row.startswith("s ")]
    assert abs(float(line.split()[1]) / 1.4 - 1) < 0.1
    r = _run(
        server, "register", path, *args, "--scale", "estimate", "--scale-range", 1, 2, "--json"
    )
    body = json.loads(r.stdout)
    assert 1 <= body["s"] <= 2 and all("s" in h for h in body["other_poses"])
    np.testing.assert_allclose(np.array(body["T"])[:3, :3], body["s"] * np.array(body["R"]))
    plain = _run(server, "register", path, *args)
    assert "s        1.0000" in plain.output  # fixed: the catalog size
    r = _run(server, "retrieve", path, "--category", "chair", "--k", "2", "--scale", "estimate")
    assert r.exit_code == 0, r.output
    lines = r.output.splitlines()
    assert lines[0].split() == ["rank", "cad_id", "distance", "chamfer", "scale"]
    assert all(0.5 <= float(row.split()[4]) <= 2 for row in lines[1:3])
    hits = json.loads(_run(server, "retrieve", path, "--category", "chair", "--json").stdout)
    assert {h["scale"] for h in hits["results"]} == {None}


def test_a_bad_scale_option_is_one_line_or_a_usage_error(server, query):
    r = _run(server, "register", query, "--category", "chair", "--scale-range", 0.5, 2)
    assert r.exit_code == 1 and "error: 422 invalid_request: scale_range is the prior" in r.output
    r = _run(server, "retrieve", query, "--category", "chair", "--scale", "metric")
    assert r.exit_code == 2 and "--scale" in r.output  # refused before any request


def test_models_add_list_delete(server, tmp_path):
    path = tmp_path / "mine.npy"
    np.save(path, generate("chair", 60).sample(3000))
    r = _run(server, "models", "add", path, "--cad-id", "cli-chair", "--category", "cli", key=True)
    assert r.exit_code == 0, r.output
    assert r.output.startswith("created cli/cli-chair:") and "(new category)" in r.output
    r = _run(server, "models", "list", "--category", "cli")
    assert r.output.splitlines()[1].split()[:2] == ["cli", "cli-chair"]
    assert "1 of 1 models" in r.output
    listed = json.loads(_run(server, "models", "list", "--limit", "3", "--json").output)
    assert len(listed["models"]) == 3
    r = _run(server, "models", "delete", "cli-chair", key=True)
    assert (r.exit_code, r.output.strip()) == (0, "deleted cli-chair")


def test_errors_are_one_line_and_exit_1(server, tmp_path, query):
    r = _run(server, "models", "delete", "nope", key=True)
    assert r.exit_code == 1 and "error: 404 unknown_model:" in r.output
    r = _run(server, "models", "delete", "demo-chair-0000")
    assert r.exit_code == 1 and "401 unauthorized" in r.output
    r = _run(server, "retrieve", tmp_path / "missing.npy", "--category", "chair")
    assert r.exit_code == 1 and "error:" in r.output


def test_without_a_category_the_chosen_one_is_printed(server, query):
    r = _run(server, "register", query, "--seed", "0")
    assert r.exit_code == 0, r.output
    assert "category chair" in r.output and "cad_id   demo-chair-0003" in r.output
    assert "runner-up table" in r.output  # the choice, on stderr
    r = _run(server, "retrieve", query, "--k", "1")
    assert r.exit_code == 0 and r.output.splitlines()[1].split()[:2] == ["1", "demo-chair-0003"]


def test_scan_writes_a_cloud_that_registers_back_to_the_printed_pose(server, tmp_path):
    out = tmp_path / "demo.npy"
    r = _run(server, "scan", out, "--category", "chair", "--partial", "--seed", "3")
    assert r.exit_code == 0, r.output
    pose = json.loads(r.stdout)  # stdout is the pose alone; the hint goes to stderr
    assert (pose["category"], pose["partial"], pose["seed"]) == ("chair", True, 3)
    assert np.shape(pose["R"]) == (3, 3) and len(pose["p"]) == 3
    xyz = np.load(out)
    assert xyz.shape == (pose["n_points"], 3) and xyz.dtype == np.float32
    assert f"corsair-client register {out} --category chair" in r.stderr
    r = _run(server, "register", out, "--cad-id", pose["cad_id"], "--seed", "0", "--json")
    R = np.array(json.loads(r.stdout)["R"])
    cos = (np.trace(R.T @ np.array(pose["R"])) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 5


def test_scan_refuses_other_files_and_reports_the_servers_errors(server, tmp_path):
    r = _run(server, "scan", tmp_path / "demo.ply")
    assert r.exit_code == 1 and "error: scan writes a .npy file" in r.output
    r = _run(server, "scan", tmp_path / "demo.npy", "--category", "sofa")
    assert r.exit_code == 1 and "error: 404 unknown_category:" in r.output
    assert not (tmp_path / "demo.npy").exists()
