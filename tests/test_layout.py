"""The dependency direction of the house, enforced: index <- service <- model <- bench, each
importing only those before it (bench may import all three); serving needs no torch; clients
never import the server."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _imports(folder: str) -> dict[str, set[str]]:
    """Top-level-qualified module names imported by each .py file under folder."""
    found = {}
    for path in (ROOT / folder).rglob("*.py"):
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module)
        found[str(path.relative_to(ROOT))] = names
    return found


def test_index_depends_on_nothing_of_ours():
    for path, names in _imports("index").items():
        ours = {n for n in names if n.split(".")[0] in {"service", "model", "clients"}}
        assert not ours, f"{path} imports {ours}"


def _ours(names: set[str], packages: set[str]) -> set[str]:
    return {n for n in names if n.split(".")[0] in packages}


def test_service_imports_neither_model_nor_bench():
    for path, names in _imports("service").items():
        bad = _ours(names, {"model", "bench", "clients", "corsair_client"})
        assert not bad, f"{path} imports {bad}: dependencies run model -> service, bench -> service"
        assert "torch" not in {n.split(".")[0] for n in names}, f"{path} imports torch"


def test_model_never_imports_bench():
    for path, names in _imports("model").items():
        bad = _ours(names, {"bench", "clients", "corsair_client"})
        assert not bad, f"{path} imports {bad}: the model's code must not need the benchmarks"


def test_the_wheel_and_the_image_carry_no_bench():
    toml = (ROOT / "pyproject.toml").read_text()
    assert 'include = ["service*", "index*", "model*"]' in toml
    dockerfile = (ROOT / "docker" / "Dockerfile").read_text()
    assert "COPY bench" not in dockerfile and "bench/" not in dockerfile


def test_model_shapes_is_numpy_only():
    for path, names in _imports("model/shapes").items():
        third_party = {n.split(".")[0] for n in names} - set(sys.stdlib_module_names)
        assert third_party <= {"numpy", "model"}, f"{path} imports {third_party}"


def test_serving_path_loads_without_torch():
    # A None entry in sys.modules makes `import torch` fail, installed or not.
    code = (
        "import sys; sys.modules['torch'] = None;"
        "import service.api.main, service.pipeline, service.cli, service.catalog, index.store;"
        "service.cli.command_line();"  # every part's commands, torch imported by none
        "print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout.strip() == "ok", out.stderr


# The one exception: the example may generate its chair with the numpy-only model.shapes.
CLIENT_EXCEPTIONS = {"clients/python/examples/register_chair.py": {"model.shapes"}}


def test_clients_never_import_the_server_torch_or_open3d():
    forbidden = {"service", "index", "model", "torch", "open3d"}
    for path, names in _imports("clients").items():
        bad = {n for n in names if n.split(".")[0] in forbidden}
        assert bad <= CLIENT_EXCEPTIONS.get(path, set()), f"{path} imports {bad}"
    sdk = {"corsair_client", "httpx", "pydantic", "numpy", "typer"}
    allowed = set(sys.stdlib_module_names) | sdk
    for path, names in _imports("clients/python/corsair_client").items():
        assert {n.split(".")[0] for n in names} <= allowed, f"{path} imports {names}"


def test_the_client_sdk_loads_without_the_server():
    blocked = "service", "index", "model", "torch", "open3d", "fastapi", "faiss"
    code = (
        f"import sys; sys.modules.update(dict.fromkeys({blocked!r}));"
        "import corsair_client, corsair_client.cli; print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout.strip() == "ok", out.stderr
