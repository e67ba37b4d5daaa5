"""Image dimensions read from the file header, so that an image is bounded before it is decoded.

A file's size says nothing about its pixels: a 389 KB PNG of one colour decodes to 20000 x 20000 (400 MB grey,
1.2 GB as colour) and was scored. The decoder allocates the whole frame before it can fail, so the bound has to be
checked on the header: PNG's IHDR, JPEG's SOF segment, BMP's info header. Those three are the formats read here
(SPEED and SPEED+ are JPEG; ``murso-edge synth`` writes JPEG or PNG); any other file is refused, because its size
could not be checked first.

Limits (docs/data.md):

- at most ``MAX_IMAGE_PIXELS`` = 4096 x 4096 = 16.8 M pixels, 7.3x a 1920 x 1200 SPEED frame (50 MB decoded as
  colour); a SPEED+ or SPEED frame, or anything a camera of that class takes, fits.
- each side at least ``MIN_IMAGE_SIDE`` = 16 pixels, the smallest side the renderer draws: the 0.74 m body spans
  13 % of the width at SPEED's median 9 m (0.74 / 9 x 3003 px of 1920), 2 pixels of a 16-pixel side and less
  further out, so a smaller image (a 1 x 1 placeholder, a thumbnail) cannot show the target, and scaling it up to
  the network input would only score an invented pose.

Standard library only, no murso_edge imports: the board runtime can carry a copy of this file unchanged.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import BinaryIO

MAX_IMAGE_PIXELS = 4096 * 4096
MIN_IMAGE_SIDE = 16
FORMATS = ("JPEG", "PNG", "BMP")

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers: C0-CF except DHT (C4), JPG (C8) and DAC (CC), which share the range
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# markers without a length field: TEM, RST0-7, SOI (EOI ends the scan for us)
_STANDALONE = frozenset([0x01, *range(0xD0, 0xD9)])


class ImageHeaderError(ValueError):
    """The header is missing, malformed, or declares an image outside the limits (message names the file)."""


def _read(f: BinaryIO, n: int, path: Path, what: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise ImageHeaderError(f"{path}: truncated {what}")
    return data


def _jpeg_size(f: BinaryIO, path: Path) -> tuple[int, int]:
    """Walk the marker segments after SOI up to the first SOF, skipping each by its length (no pixel data read)."""
    while True:
        byte = _read(f, 1, path, "JPEG header (no frame header before the end of the file)")
        if byte != b"\xff":
            raise ImageHeaderError(f"{path}: malformed JPEG header (expected a marker, got byte {byte.hex()})")
        marker = byte[0]
        while marker == 0xFF:  # fill bytes before a marker
            marker = _read(f, 1, path, "JPEG header")[0]
        if marker in _STANDALONE:
            continue
        if marker in (0xD9, 0xDA):  # EOI or start of scan before any frame header
            raise ImageHeaderError(f"{path}: malformed JPEG (no frame header before the image data)")
        (length,) = struct.unpack(">H", _read(f, 2, path, "JPEG segment"))
        if length < 2:
            raise ImageHeaderError(f"{path}: malformed JPEG segment length {length}")
        if marker in _SOF:
            _precision, height, width = struct.unpack(">BHH", _read(f, 5, path, "JPEG frame header"))
            if height == 0:  # the height would come later in a DNL segment: nothing decodes those here
                raise ImageHeaderError(f"{path}: JPEG frame header without a height (DNL) is not supported")
            return width, height
        f.seek(length - 2, 1)


def image_size(path: Path | str) -> tuple[str, int, int]:
    """(format, width, height) from the header of a JPEG, PNG or BMP file, reading a few hundred bytes at most
    (plus seeks over JPEG metadata segments). Raises :class:`ImageHeaderError` for anything else."""
    path = Path(path)
    with path.open("rb") as f:
        head = f.read(26)
        if not head:
            raise ImageHeaderError(f"{path}: empty image file")
        if head[:3] == b"\xff\xd8\xff":
            f.seek(2)
            return ("JPEG", *_jpeg_size(f, path))
        if head[:8] == _PNG_SIGNATURE:
            if len(head) < 24 or head[12:16] != b"IHDR":
                raise ImageHeaderError(f"{path}: malformed PNG (no IHDR chunk first)")
            width, height = struct.unpack(">II", head[16:24])
            return "PNG", width, height
        if head[:2] == b"BM" and len(head) >= 26:
            (dib,) = struct.unpack("<I", head[14:18])
            if dib == 12:  # BITMAPCOREHEADER: 16-bit sizes
                width, height = struct.unpack("<HH", head[18:22])
            elif dib >= 40:
                width, height = struct.unpack("<ii", head[18:26])
            else:
                raise ImageHeaderError(f"{path}: malformed BMP (info header of {dib} bytes)")
            return "BMP", abs(width), abs(height)  # a negative height is a top-down bitmap
    raise ImageHeaderError(f"{path}: not a readable image (not a {', '.join(FORMATS[:-1])} or {FORMATS[-1]} file)")


def check_image_size(
    path: Path | str, max_pixels: int = MAX_IMAGE_PIXELS, min_side: int = MIN_IMAGE_SIDE
) -> tuple[int, int]:
    """(width, height) of the image at ``path`` if it is within the limits; :class:`ImageHeaderError` if not."""
    fmt, width, height = image_size(path)
    if width * height > max_pixels:
        raise ImageHeaderError(
            f"{path}: {fmt} image of {width} x {height} = {width * height} pixels, more than the {max_pixels} "
            "an image may have (it would be decoded in full before anything could refuse it)"
        )
    if min(width, height) < min_side:
        raise ImageHeaderError(
            f"{path}: {fmt} image of {width} x {height} pixels, a side below the minimum of {min_side} "
            "(too small to show the target)"
        )
    return width, height
