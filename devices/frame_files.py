"""How big a saved frame is, from its header alone: refuse one too large before decoding it.

A 20000 × 20000 PNG is a few megabytes on disk and 10 GiB once decoded and filtered;
:func:`check_frame_file` reads only the header (TIFF tags, the ``.npy`` header, a PNG's
IHDR, a JPEG's frame marker) and raises :class:`FrameTooLarge` past ``max_pixels``.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

#: 8192 × 8192: four times the 2048² sensor side, ~128 MiB as 16-bit.
MAX_FRAME_PIXELS = 8192 * 8192


class FrameTooLarge(ValueError):
    """A frame file whose header says it is larger than allowed."""


def frame_file_shape(path: Path) -> tuple[int, ...] | None:
    """The array shape the file would decode to (rows, cols[, channels]), or None when the
    header does not say (an unknown format: the decoder's own checks apply)."""
    suffix = path.suffix.lower()
    if suffix in (".tif", ".tiff"):
        import tifffile

        with tifffile.TiffFile(path) as tif:
            return tuple(int(n) for n in tif.series[0].shape) if tif.series else None
    if suffix == ".npy":
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _, _ = read(f)
        return tuple(int(n) for n in shape)
    with open(path, "rb") as f:
        head = f.read(32)
        if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
            width, height = struct.unpack(">II", head[16:24])
            return (height, width)
        if head[:2] == b"\xff\xd8":
            return _jpeg_shape(f)
    return None


def _jpeg_shape(f) -> tuple[int, int] | None:
    f.seek(2)
    while True:
        marker = f.read(2)
        if len(marker) < 2 or marker[0] != 0xFF:
            return None
        if marker[1] in (0xD8, 0x01) or 0xD0 <= marker[1] <= 0xD7:
            continue
        size = struct.unpack(">H", f.read(2))[0]
        if 0xC0 <= marker[1] <= 0xCF and marker[1] not in (0xC4, 0xC8, 0xCC):
            _, height, width = struct.unpack(">BHH", f.read(5))
            return (height, width)
        f.seek(size - 2, 1)


def check_frame_file(path: Path, max_pixels: int = MAX_FRAME_PIXELS) -> None:
    """Raise :class:`FrameTooLarge` if the header of ``path`` says more than
    ``max_pixels`` (rows × cols); a header that cannot be read is left to the decoder."""
    try:
        shape = frame_file_shape(path)
    except (OSError, ValueError, struct.error):
        return
    if shape is None or len(shape) < 2:
        return
    pixels = int(np.prod(shape[:2], dtype=np.int64))
    if pixels > max_pixels:
        raise FrameTooLarge(
            f"{shape[0]} × {shape[1]} px ({pixels / 1e6:.0f} Mpx) is larger than "
            f"the {max_pixels / 1e6:.0f} Mpx a frame may have; not read"
        )
