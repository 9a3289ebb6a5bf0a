"""The linters are part of the test suite: ruff on the whole tree, mypy on common/ and services/."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=600)


def test_ruff_is_clean():
    out = _run("ruff", "check", ".")
    assert out.returncode == 0, out.stdout + out.stderr


def test_mypy_is_clean_on_common_and_services():
    out = _run("mypy")
    assert out.returncode == 0, out.stdout + out.stderr


def test_the_code_and_docs_cite_only_documents_the_repository_holds():
    """A comment or page that cites a document (a page under docs/, an upper-case name such as the
    README, a Markdown link to a page) cites one that is here: the project stands on its own."""
    import re

    patterns = [(re.compile(r"(?<![\w./-])(docs/[\w./-]+\.md)\b"), "root"),
                (re.compile(r"(?<![\w./-])([A-Z][A-Z0-9_]*\.md)\b"), "root or here"),
                (re.compile(r"\]\(([^)#\s:]+\.md)(?:#[^)]*)?\)"), "here")]
    missing = []
    for path in sorted(ROOT.rglob("*")):
        rel = path.relative_to(ROOT)
        if (rel.parts[0].startswith(".") or rel.parts[0] == "runs" or not path.is_file()
                or path.suffix not in {".py", ".md", ".sh", ".yaml", ".yml", ".toml"}):
            continue
        for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            for pattern, where in patterns:
                for name in pattern.findall(line):
                    bases = {"root": [ROOT], "here": [path.parent], "root or here": [ROOT, path.parent]}[where]
                    if not any((base / name).is_file() for base in bases):
                        missing.append(f"{rel}:{lineno}: {name}")
    assert not missing, "\n".join(missing)
