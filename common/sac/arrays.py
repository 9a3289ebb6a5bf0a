"""Named float/int arrays on disk: atomic ``.npz`` writes, loads that never unpickle (no torch here).

Used for replay buffers and agent checkpoints. ``np.load(..., allow_pickle=False)`` refuses object
arrays, so loading a file can never execute code.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from common.atomic import atomic_write


def save_npz(path: str | Path, arrays: Mapping[str, np.ndarray]) -> None:
    """Write ``arrays`` to ``path`` as an uncompressed ``.npz``, atomically.

    The data goes to a temporary file in the same directory, is flushed and fsynced, then renamed over
    ``path``: a reader sees either the old file or the complete new one, never a partial write.
    """
    for key, value in arrays.items():
        if np.asarray(value).dtype == object:
            raise TypeError(f"{key}: object arrays cannot be saved without pickle")
    named: dict[str, Any] = {k: np.asarray(v) for k, v in arrays.items()}
    atomic_write(path, lambda f: np.savez(f, **named))


def load_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Read every array of an ``.npz`` written by :func:`save_npz` (``allow_pickle=False``)."""
    with np.load(Path(path), allow_pickle=False) as data:
        return {key: data[key] for key in data.files}
