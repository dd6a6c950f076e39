"""What can be checked about the image and the compose file without a Docker engine: they name
paths, commands and settings that exist, the image starts the command the test suite starts
(tests/test_scale_out.py), and its runtime stage installs no torch and no compilers."""

import json
import re
from pathlib import Path

import typer.main
import yaml
from pydantic import BaseModel
from typer.testing import CliRunner

from service.api.main import create_app
from service.cli import command_line
from service.settings import Settings

app = command_line()

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
DOCKERFILE = (DOCKER / "Dockerfile").read_text()
COMPOSE = yaml.safe_load((DOCKER / "compose.yaml").read_text())
NGINX_CONF = (DOCKER / "nginx.conf").read_text()

# The image's entry command, which tests/test_scale_out.py starts with loopback addresses.
ENTRY_COMMAND = ("corsair", "serve", "--host", "0.0.0.0", "--port", "8000")
PORT = 8000
# Variables of the image that are not corsair settings: the numerical libraries' threads.
THREAD_VARIABLES = {"OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"}
# libpq's, read by psycopg: the catalog database's password, kept out of CORSAIR_CATALOG__URL.
LIBPQ_VARIABLES = {"PGPASSWORD"}
COMPILERS = ("gcc", "g++", "clang", "build-essential", "make", "cmake", "-dev")


def instructions(text: str = DOCKERFILE) -> list[tuple[str, str, str]]:
    """(stage, KEYWORD, arguments) of each instruction, continuation lines joined."""
    joined = re.sub(r"\\\n", " ", "\n".join(ln for ln in text.splitlines() if ln[:1] != "#"))
    out, stage = [], ""
    for line in filter(None, (ln.strip() for ln in joined.splitlines())):
        keyword, _, args = line.partition(" ")
        if keyword == "FROM":
            stage = args.split(" AS ")[-1]
        out.append((stage, keyword, " ".join(args.split())))
    return out


def stage(name: str) -> list[tuple[str, str]]:
    return [(k, a) for s, k, a in instructions() if s == name]


def image_env() -> dict[str, str]:
    """The ENV of the runtime stage."""
    pairs = (a for k, a in stage("runtime") if k == "ENV")
    return dict(p.split("=", 1) for args in pairs for p in args.split())


def entry_command() -> list[str]:
    (cmd,) = [json.loads(a) for k, a in stage("runtime") if k == "CMD"]
    return cmd


def corsair_services() -> dict[str, dict]:
    """The compose services that run the corsair image (not nginx, not PostgreSQL)."""
    return {n: s for n, s in COMPOSE["services"].items() if s.get("image") == "corsair:latest"}


def compose_default(value: str) -> str:
    """A compose value with each ${VAR:-default} replaced by its default."""
    return re.sub(r"\$\{\w+:-([^}]*)\}", r"\1", str(value))


def test_the_entry_command_is_the_one_the_tests_start():
    assert entry_command() == list(ENTRY_COMMAND)
    r = CliRunner().invoke(app, [*ENTRY_COMMAND[1:], "--help"])
    assert r.exit_code == 0, r.output
    assert f"EXPOSE {PORT}" in DOCKERFILE and ENTRY_COMMAND[-1] == str(PORT)


def test_the_image_builds_the_index_it_serves():
    index_dir = image_env()["CORSAIR_INDEX_DIR"]
    assert ("RUN", f"corsair index demo --out {index_dir}") in stage("runtime")
    # ... and compose keeps it in the named volume, which Docker fills from the image.
    for name in ("corsair", "replica"):
        assert f"corsair-index:{index_dir}" in COMPOSE["services"][name]["volumes"]


def test_every_copied_path_exists_and_is_in_the_build_context():
    ignore = (DOCKER / "Dockerfile.dockerignore").read_text().split()
    assert "*" in ignore, "the build context lets in only what is listed"
    stages = {s for s, _, _ in instructions()}
    copies = [a.split() for _, k, a in instructions() if k == "COPY"]
    assert copies
    for *sources, _dest in copies:
        if sources[0].startswith("--from="):
            assert sources[0].removeprefix("--from=") in stages
            continue
        for path in sources:
            assert (ROOT / path).exists(), f"Dockerfile copies missing {path}"
            # The path, or a folder above it, is let in.
            parts = path.rstrip("/").split("/")
            let_in = {"!" + "/".join(parts[:i]) + end for i in range(1, len(parts) + 1)
                      for end in ("", "/")}  # fmt: skip
            assert let_in & set(ignore), f"{path} is not in the context"


def test_the_runtime_stage_has_no_torch_and_no_compilers():
    runtime = " ".join(a for k, a in stage("runtime") if k in ("RUN", "COPY"))
    assert "torch" not in runtime.replace("find_spec('torch')", "")  # that one checks for it
    assert "[train]" not in DOCKERFILE
    packages = re.search(r"apt-get install -y --no-install-recommends ([^&]+)", runtime).group(1)
    assert set(packages.split()) == {"libusb-1.0-0", "libgl1", "libegl1", "libgomp1"}
    assert not any(c in runtime.split() or c in packages for c in COMPILERS)
    # It installs the wheels of the build stage only, and those of the runtime dependencies.
    assert "pip install --no-cache-dir --no-index --find-links=/wheels corsair" in runtime
    pyproject = (ROOT / "pyproject.toml").read_text()
    deps = re.search(r"^dependencies = \[(.*?)^\]", pyproject, flags=re.M | re.S).group(1)
    assert not re.search(r'"(torch|onnx)\b', deps)  # the train extra's; onnxruntime is fine
    assert re.fullmatch(r"python:3\.11-slim(-\w+)? AS runtime", stage("runtime")[0][1])


def test_the_compiled_kernels_are_cached_where_the_service_user_can_write():
    """numba uses a cache folder only where it can write: compiled as root into site-packages,
    the kernels would be compiled again by every container."""
    runtime = stage("runtime")
    user = runtime.index(("USER", "corsair"))
    (compile_step,) = [
        i for i, (k, a) in enumerate(runtime) if k == "RUN" and "service.geometry.kernels" in a
    ]
    assert compile_step > user
    assert image_env()["NUMBA_CACHE_DIR"].startswith("/home/corsair/")
    # Every module with compiled kernels is imported there, so none compiles in a container.
    compiling = {
        ".".join(path.relative_to(ROOT).with_suffix("").parts)
        for path in (ROOT / "service").rglob("*.py")
        if "@compiled(" in path.read_text()
    }
    imported = set(re.findall(r"service(?:\.\w+)+", runtime[compile_step][1]))
    cellgrid = {"service.cellgrid"}  # imported by the ICP kernels (and geometry.distance)
    assert compiling - cellgrid <= imported, compiling - cellgrid - imported


def test_the_healthcheck_asks_for_readiness_on_the_served_port():
    (check,) = [a for k, a in stage("runtime") if k == "HEALTHCHECK"]
    url = re.search(r"http://127\.0\.0\.1:(\d+)(/\w+)", check)
    assert url and int(url.group(1)) == PORT
    paths = create_app(Settings()).openapi()["paths"]
    assert url.group(2) == "/ready" and "get" in paths["/ready"]


def test_every_variable_of_the_image_and_compose_is_a_setting():
    serve = typer.main.get_command(app).commands["serve"]
    cli_vars = {p.envvar for p in serve.params if p.envvar}
    names = set(image_env()) | {
        v for s in corsair_services().values() for v in s.get("environment", {})
    }
    not_settings = THREAD_VARIABLES | LIBPQ_VARIABLES | {"PYTHONUNBUFFERED", "NUMBA_CACHE_DIR"}
    for name in sorted(names - not_settings):
        assert _is_setting(name) or name in cli_vars, f"{name} is neither a setting nor an option"


def _is_setting(name: str) -> bool:
    if not name.startswith("CORSAIR_"):
        return False
    fields, model = name.removeprefix("CORSAIR_").lower().split("__"), Settings
    for i, field in enumerate(fields):
        if model is None or field not in model.model_fields:
            return False
        annotation = model.model_fields[field].annotation
        nested = isinstance(annotation, type) and issubclass(annotation, BaseModel)
        model = annotation if nested and i < len(fields) - 1 else None
    return True


def test_the_image_settings_are_valid(monkeypatch):
    for name, value in image_env().items():
        monkeypatch.setenv(name, value)
    settings = Settings()
    assert str(settings.index_dir) == image_env()["CORSAIR_INDEX_DIR"]
    assert settings.reload_interval_s > 0  # replicas sharing the volume see each other's writes


def test_compose_builds_the_image_from_files_that_exist():
    for name in ("corsair", "replica"):
        build = COMPOSE["services"][name]["build"]
        context = (DOCKER / build["context"]).resolve()
        assert context == ROOT and (context / build["dockerfile"]) == DOCKER / "Dockerfile"
        assert "command" not in COMPOSE["services"][name]  # the image's CMD, checked above


def test_compose_serves_one_replica_on_8000_by_default():
    corsair = COMPOSE["services"]["corsair"]
    assert "profiles" not in corsair
    (port,) = corsair["ports"]
    assert compose_default(port) == f"{PORT}:{PORT}"
    assert set(COMPOSE["volumes"]) == {"corsair-index", "corsair-catalog-db"}


def test_the_scale_profile_puts_replicas_behind_nginx():
    services = COMPOSE["services"]
    replica, lb = services["replica"], services["lb"]
    assert replica["profiles"] == lb["profiles"] == ["scale"]
    assert "ports" not in replica and int(compose_default(replica["deploy"]["replicas"])) >= 2
    assert lb["depends_on"] == {"replica": {"condition": "service_healthy"}}
    # nginx's image is recent enough for `resolve` in an upstream (open source since 1.27.3).
    assert tuple(map(int, re.match(r"nginx:(\d+)\.(\d+)", lb["image"]).groups())) >= (1, 28)
    (volume,) = lb["volumes"]
    source, target, _ = volume.split(":")
    assert (DOCKER / source).is_file() and target == "/etc/nginx/nginx.conf"
    # Its upstream is the replica service, on the port the image serves.
    assert re.search(rf"^\s*server replica:{PORT} resolve ", NGINX_CONF, flags=re.M)


def test_nginx_routes_around_failed_replicas():
    retry = re.search(r"proxy_next_upstream (.+);", NGINX_CONF).group(1).split()
    assert {"error", "timeout", "http_502", "http_503"} <= set(retry)
    assert re.search(r"server replica:\S+ .*max_fails=\d+ fail_timeout=\d+s;", NGINX_CONF)
    assert "add_header X-Upstream $upstream_addr always;" in NGINX_CONF


def test_the_postgres_profile_serves_the_catalog_from_postgresql(monkeypatch):
    services = COMPOSE["services"]
    db, migrate, replica, lb = (services[n] for n in ("postgres", "migrate", "pg-replica", "pg-lb"))
    assert {n for n, s in services.items() if s.get("profiles") == ["postgres"]} == {
        "postgres", "migrate", "pg-replica", "pg-lb",
    }  # fmt: skip
    assert db["image"] == "postgres:15" and "ports" not in db
    assert "corsair-catalog-db:/var/lib/postgresql/data" in db["volumes"]
    env = db["environment"]
    url = f"postgresql://{env['POSTGRES_USER']}@postgres:5432/{env['POSTGRES_DB']}"
    # The replicas read the catalog from it, with the password it was given, and no folder.
    assert replica["environment"]["CORSAIR_CATALOG__URL"] == url
    for service in (migrate, replica):
        assert compose_default(service["environment"]["PGPASSWORD"]) == compose_default(
            env["POSTGRES_PASSWORD"]
        )
        assert service["depends_on"]["postgres"] == {"condition": "service_healthy"}
    monkeypatch.setenv("CORSAIR_CATALOG__URL", url)
    assert Settings().catalog_location == url
    assert replica["volumes"] == [] and "ports" not in replica
    assert replica["depends_on"]["migrate"] == {"condition": "service_completed_successfully"}
    assert replica["networks"]["default"]["aliases"] == ["replica"]  # nginx.conf's upstream
    assert lb["depends_on"] == {"pg-replica": {"condition": "service_healthy"}}
    assert lb["volumes"] == services["lb"]["volumes"]
    # The one-shot copy: the image's demo catalog into the database, once, never restarted.
    index_dir = image_env()["CORSAIR_INDEX_DIR"]
    assert migrate["restart"] == "no"
    assert migrate["command"] == ["corsair", "index", "migrate", index_dir, url, "--if-empty"]
    assert f"corsair-index:{index_dir}" in migrate["volumes"]
    r = CliRunner().invoke(app, [*migrate["command"][1:], "--help"])
    assert r.exit_code == 0, r.output
