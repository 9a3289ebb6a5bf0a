"""The local stand-in for `python:3.11-slim` (tests/docker/make_base_image.sh) exists and works.

CI has a Docker engine but no registry, so deploy/'s Dockerfiles build on this stand-in. No Docker
is a failure here, not a skip. Once the image exists this takes about a second; making it takes
about a minute (as root).
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tests" / "docker" / "make_base_image.sh"
IMAGE = "python:3.11-slim"

pytestmark = pytest.mark.docker

CHECK = """
set -e
python -c 'import sys; assert sys.version_info[:2] == (3, 11), sys.version'
python3 -c 'import ssl, sqlite3, venv'
pip --version >/dev/null
python -m venv /tmp/venv
/tmp/venv/bin/python -c 'import sys; assert sys.prefix == "/tmp/venv", sys.prefix'
"""


def _run(*args: str, timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(args), capture_output=True, text=True, timeout=timeout)


def test_base_image_is_python_311_with_pip_and_venv():
    docker = shutil.which("docker")
    assert docker, "the 'docker' command is missing: CI must have a Docker engine to build deploy/"

    made = _run("bash", str(SCRIPT), timeout=540)
    assert made.returncode == 0, made.stdout + made.stderr

    again = _run("bash", str(SCRIPT), timeout=60)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "nothing to do" in again.stderr, again.stderr

    checked = _run(docker, "run", "--rm", "--network", "none", IMAGE, "sh", "-c", CHECK, timeout=120)
    assert checked.returncode == 0, checked.stdout + checked.stderr
