"""Checkpoint sets: the files of one moment (weights, optimiser, replay, counters), written as a unit.

A learner's checkpoint is several files that only make sense together: counters that do not match the
weights resume a different run. Each checkpoint is therefore a *set*, switched atomically::

    <root>/sets/00000007/     a complete set: its files and manifest.json (each file's size and sha256)
    <root>/CURRENT            the name of the newest complete set, one line, replaced atomically

:func:`write_set` writes every file into ``sets/.00000008.partial/``, fsyncs them, writes the manifest
last, renames the directory to ``sets/00000008`` and only then replaces ``CURRENT``. A crash (SIGKILL,
power loss) at any moment leaves ``CURRENT`` naming the old set or the new one, never a mixture, and a
half-written set is never named. :func:`latest_set` verifies sizes and checksums and falls back to the
newest older set that verifies (e.g. a disk that lost the newest set's data). The newest
:data:`KEEP` sets are kept; partial directories of crashed writes are removed by the next write.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.atomic import atomic_write

MANIFEST = "manifest.json"
CURRENT = "CURRENT"
SETS = "sets"
FORMAT_VERSION = 1
KEEP = 2
"""Complete sets kept: the current one and the one before it (the fallback)."""


class CheckpointError(ValueError):
    """Checkpoint sets exist under a root but none of them is complete and intact."""


@dataclass(frozen=True)
class CheckpointSet:
    """One complete, verified set: its directory and its manifest's ``meta``."""

    path: Path
    meta: dict[str, Any]

    def file(self, name: str) -> Path:
        return self.path / name

    def has(self, name: str) -> bool:
        return (self.path / name).is_file()


def write_set(root: str | Path, writers: Mapping[str, Callable[[Path], None]],
              meta: Mapping[str, Any] | None = None) -> CheckpointSet:
    """Write one set: ``writers[name](path)`` writes the file ``name``; then switch ``CURRENT`` to it."""
    root = Path(root)
    sets = root / SETS
    sets.mkdir(parents=True, exist_ok=True)
    for stale in sets.glob(".*.partial"):  # a write that crashed: never named by CURRENT
        shutil.rmtree(stale, ignore_errors=True)
    number = max((int(p.name) for p in sets.iterdir() if p.name.isdigit()), default=0) + 1
    name = f"{number:08d}"
    partial = sets / f".{name}.partial"
    partial.mkdir()
    files: dict[str, dict[str, Any]] = {}
    for file_name, write in writers.items():
        if "/" in file_name or file_name in (MANIFEST, "") or file_name.startswith("."):
            raise ValueError(f"checkpoint file name {file_name!r}: a plain name other than {MANIFEST!r}")
        write(partial / file_name)
        files[file_name] = _describe(partial / file_name)
    manifest: dict[str, Any] = {"format_version": FORMAT_VERSION, "files": files, "meta": dict(meta or {})}
    _write_text(partial / MANIFEST, json.dumps(manifest, indent=1))
    _fsync_dir(partial)
    os.replace(partial, sets / name)
    _fsync_dir(sets)
    _write_text(root / CURRENT, name + "\n")
    _fsync_dir(root)
    complete = sorted(p for p in sets.iterdir() if p.name.isdigit())
    for old in complete[:-KEEP]:
        shutil.rmtree(old, ignore_errors=True)
    return CheckpointSet(sets / name, manifest["meta"])


def latest_set(root: str | Path) -> CheckpointSet | None:
    """The newest complete and intact set under ``root``; None if none was ever written.

    Tries the set ``CURRENT`` names first, then older ones, newest first. Raises :class:`CheckpointError`
    (naming each set and what is wrong with it) when sets exist but none verifies.
    """
    root = Path(root)
    sets = root / SETS
    if not sets.is_dir():
        return None
    candidates = sorted((p for p in sets.iterdir() if p.name.isdigit()), reverse=True)
    current = root / CURRENT
    if current.is_file():
        named = sets / current.read_text().strip()
        candidates = [named] + [p for p in candidates if p != named]
    problems = []
    for path in candidates:
        problem = verify(path)
        if problem is None:
            manifest = json.loads((path / MANIFEST).read_text())
            return CheckpointSet(path, dict(manifest.get("meta", {})))
        problems.append(f"{path.name}: {problem}")
    if not problems:
        return None
    raise CheckpointError(f"no intact checkpoint set under {root}: " + "; ".join(problems))


def verify(path: Path) -> str | None:
    """None if the set at ``path`` is complete (every manifest file there, same size and sha256), else why not."""
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except FileNotFoundError:
        return "no manifest"
    except (OSError, ValueError) as exc:
        return f"unreadable manifest ({exc})"
    if not isinstance(manifest, dict) or manifest.get("format_version") != FORMAT_VERSION:
        return "not a checkpoint manifest of format version 1"
    files = manifest.get("files")
    if not isinstance(files, dict):
        return "manifest without files"
    for name, expected in files.items():
        try:
            actual = _describe(path / str(name))
        except OSError:
            return f"{name} missing"
        if actual != expected:
            return f"{name} differs from the manifest (size {actual['size']}, expected {expected.get('size')})"
    return None


def _describe(path: Path) -> dict[str, Any]:
    digest = hashlib.sha256()
    size = 0
    with path.open("rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
            size += len(chunk)
    return {"size": size, "sha256": digest.hexdigest()}


def _write_text(path: Path, text: str) -> None:
    def write(f: Any) -> None:
        f.write(text)

    atomic_write(path, write, binary=False)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
