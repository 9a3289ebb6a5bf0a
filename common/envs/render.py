"""Small image helpers with no dependency beyond numpy and the standard library.

``write_png`` stores an RGB (or RGBA) ``uint8`` image as a PNG file, e.g. an env's ``render()`` or a
value heatmap; ``colormap`` turns numbers into colours for such heatmaps.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# Anchors of a perceptually ordered dark-purple -> blue -> teal -> green -> yellow ramp (viridis-like),
# interpolated linearly between them.
_RAMP = np.array(
    [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64
)


def encode_png(rgb: np.ndarray) -> bytes:
    """The bytes of a PNG file holding ``rgb``: an ``(H, W, 3)`` or ``(H, W, 4)`` ``uint8`` array."""
    image = np.asarray(rgb)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] not in (3, 4):
        raise ValueError(f"expected an (H, W, 3) or (H, W, 4) uint8 image, got {image.dtype} {image.shape}")
    height, width, channels = image.shape
    if height == 0 or width == 0:
        raise ValueError(f"cannot encode an empty image of shape {image.shape}")
    colour_type = 2 if channels == 3 else 6  # truecolour, truecolour with alpha
    # Each scanline starts with its filter type; 0 ("none") keeps the encoder trivial.
    raw = np.zeros((height, 1 + width * channels), dtype=np.uint8)
    raw[:, 1:] = np.ascontiguousarray(image).reshape(height, width * channels)
    header = struct.pack(">IIBBBBB", width, height, 8, colour_type, 0, 0, 0)
    return b"".join(
        [
            _PNG_SIGNATURE,
            _chunk(b"IHDR", header),
            _chunk(b"IDAT", zlib.compress(raw.tobytes(), 6)),
            _chunk(b"IEND", b""),
        ]
    )


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write ``rgb`` (see :func:`encode_png`) to ``path`` as a PNG file; returns the path."""
    out = Path(path)
    out.write_bytes(encode_png(rgb))
    return out


def colormap(values: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """RGB ``uint8`` colours (shape ``values.shape + (3,)``) of ``values`` on ``[vmin, vmax]``.

    Values outside the range take the colour of its nearest end; NaN maps to the low end (callers
    paint missing values themselves).
    """
    v = np.asarray(values, dtype=np.float64)
    span = vmax - vmin
    t = (v - vmin) / span if span > 0 else np.full_like(v, 0.5)
    t = np.clip(np.nan_to_num(t, nan=0.0), 0.0, 1.0) * (len(_RAMP) - 1)
    lo = np.minimum(np.floor(t).astype(np.intp), len(_RAMP) - 2)
    frac = (t - lo)[..., None]
    rgb = _RAMP[lo] * (1.0 - frac) + _RAMP[lo + 1] * frac
    return np.rint(rgb).astype(np.uint8)


def _chunk(kind: bytes, data: bytes) -> bytes:
    crc = zlib.crc32(kind + data) & 0xFFFFFFFF
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)
