"""What can be checked about the image without a Docker engine: it copies paths that exist and
starts the service with a command line the CLI accepts."""

import json
import re
from pathlib import Path

from typer.testing import CliRunner

from service.cli import app

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = (ROOT / "docker" / "Dockerfile").read_text()


def test_every_copied_path_exists():
    copies = re.findall(r"^COPY (.+) \S+$", DOCKERFILE, flags=re.M)
    assert copies
    for line in copies:
        for path in line.split():
            assert (ROOT / path).exists(), f"Dockerfile copies missing {path}"


def test_the_entry_command_is_a_valid_serve_command_line():
    cmd = json.loads(re.search(r"^CMD (\[.+\])$", DOCKERFILE, flags=re.M).group(1))
    assert cmd[:2] == ["corsair", "serve"]
    r = CliRunner().invoke(app, [*cmd[1:], "--help"])
    assert r.exit_code == 0, r.output
    # The index it serves is the one the image builds.
    assert f"corsair index demo --out {cmd[cmd.index('--index') + 1]}" in DOCKERFILE


def test_the_image_installs_no_training_extra():
    instructions = [ln for ln in DOCKERFILE.splitlines() if not ln.startswith("#")]
    assert not any("torch" in ln or "[train]" in ln for ln in instructions)
