"""PNG checks that do not go through matplotlib's writer: the header is parsed by hand."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from the IHDR chunk, after checking the signature and the chunk's CRC."""
    data = Path(path).read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path} is not a PNG"
    length, kind = struct.unpack(">I4s", data[8:16])
    assert kind == b"IHDR" and length == 13
    body = data[16 : 16 + length]
    (crc,) = struct.unpack(">I", data[16 + length : 20 + length])
    assert zlib.crc32(kind + body) == crc, "IHDR CRC mismatch"
    return struct.unpack(">II", body[:8])


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 pixels of a PNG (Pillow, a decoder independent of the Agg writer)."""
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def count_colour(pixels: np.ndarray, rgb, tol: int = 12) -> int:
    """How many pixels are within ``tol`` of ``rgb`` in every channel."""
    diff = np.abs(pixels.astype(int) - np.asarray(rgb, dtype=int)[None, None, :])
    return int((diff.max(axis=2) <= tol).sum())


def hex_rgb(colour: str) -> tuple[int, int, int]:
    from matplotlib.colors import to_rgb

    return tuple(int(round(255 * c)) for c in to_rgb(colour))
