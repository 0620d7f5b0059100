"""Cheap open-time checks of image and PFM files: read the header and the file's size, never decode.

A dataset can run these over every file when it opens, so a broken or truncated view is refused before
any work starts instead of mid-run. PNG: signature, IHDR (size, colour type) and the closing IEND chunk.
JPEG: SOI, the SOFn frame header (size, components) and an EOI marker in the last 4 KiB (some cameras
append data after it). Other formats are decoded once with OpenCV (not cheap; none of our datasets uses
them). PFM: the three header lines and the exact data size they imply.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

import cv2

from common.data.io import read_pfm_header
from common.errors import DataError

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}  # colour type -> channels (palette decodes to RGB)
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_JPEG_TAIL = 4096
_PNG_HEAD = 64  # signature + IHDR (33 bytes)
_JPEG_HEAD = 1 << 16


@dataclass(frozen=True)
class ImageHeader:
    """What a header says: size in pixels, channels as stored, format ("png", "jpeg" or OpenCV-decoded)."""

    width: int
    height: int
    channels: int
    format: str


def _png_header(path: Path, head: bytes, tail: bytes) -> ImageHeader:
    if len(head) < 33 or head[12:16] != b"IHDR":
        raise DataError(path, "broken PNG: no IHDR chunk after the signature")
    width, height, _depth, colour = struct.unpack(">IIBB", head[16:26])
    if width == 0 or height == 0 or colour not in _PNG_CHANNELS:
        raise DataError(path, f"broken PNG: IHDR says {width}x{height}, colour type {colour}")
    if not tail.endswith(_PNG_IEND):
        raise DataError(path, "truncated PNG: the file does not end with an IEND chunk")
    return ImageHeader(width, height, _PNG_CHANNELS[colour], "png")


def _jpeg_header(path: Path, data: bytes, tail: bytes) -> ImageHeader:
    """Walk the marker segments from SOI to the first SOFn; ``data`` is the file's start (64 KiB)."""
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            raise DataError(path, f"broken JPEG: expected a marker at byte {pos}")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # stand-alone markers
            pos += 2
            continue
        (length,) = struct.unpack(">H", data[pos + 2 : pos + 4])
        if marker in _JPEG_SOF:
            if pos + 10 > len(data):
                break
            height, width, components = struct.unpack(">HHB", data[pos + 5 : pos + 10])
            if width == 0 or height == 0:
                raise DataError(path, f"broken JPEG: frame header says {width}x{height}")
            if b"\xff\xd9" not in tail:
                raise DataError(path, "truncated JPEG: no end-of-image marker near the end of the file")
            return ImageHeader(width, height, components, "jpeg")
        if marker == 0xDA or length < 2:
            break
        pos += 2 + length
    raise DataError(path, "broken JPEG: no frame header (SOFn) found")


def read_image_header(path: str | Path) -> ImageHeader:
    """The size and channels of an image file from its header (PNG, JPEG; others are decoded once).

    Raises DataError naming the file: missing, empty, truncated (PNG without IEND, JPEG without EOI),
    broken header, not an image."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(_PNG_HEAD)
            if head.startswith(b"\xff\xd8"):  # JPEG: the frame header may follow up to 64 KiB of EXIF
                head += f.read(_JPEG_HEAD - len(head))
            tail_bytes = len(_PNG_IEND) if head.startswith(_PNG_SIGNATURE) else _JPEG_TAIL
            size = f.seek(0, 2)
            f.seek(max(size - tail_bytes, 0))
            tail = f.read()
    except OSError as e:
        raise DataError(path, f"cannot read image: {e.strerror or e}") from None
    if not head:
        raise DataError(path, "empty image file")
    if head.startswith(_PNG_SIGNATURE):
        return _png_header(path, head, tail)
    if head.startswith(b"\xff\xd8"):
        return _jpeg_header(path, head, tail)
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DataError(path, "cannot read image (not a PNG, JPEG or other format OpenCV reads)")
    return ImageHeader(image.shape[1], image.shape[0], 1 if image.ndim == 2 else image.shape[2], "opencv")


def check_image_header(path: str | Path, expected_size: tuple[int, int] | None = None) -> ImageHeader:
    """:func:`read_image_header`, and DataError naming the file unless its size is ``expected_size`` (W, H)."""
    header = read_image_header(path)
    if expected_size is not None and (header.width, header.height) != tuple(expected_size):
        w, h = expected_size
        raise DataError(path, f"is {header.width}x{header.height} (WxH), expected {w}x{h}")
    return header


def check_pfm_file(
    path: str | Path, expected_shape: tuple[int, int] | None = None, channels: int | None = None
) -> tuple[int, int, int]:
    """(H, W, channels) of a PFM from its header, checked against the file's size (no data read).

    DataError naming the file: a bad header or scale line, a size that is not header + H*W*C*4 bytes (truncated or too
    long), or a mismatch with ``expected_shape`` (H, W) or ``channels``."""
    path = Path(path)
    height, width, stored = read_pfm_header(path)
    if height == 0 or width == 0:
        raise DataError(path, f"expected 'WIDTH HEIGHT' (positive integers), found {width} {height}", 2)
    if channels is not None and stored != channels:
        raise DataError(path, f"has {stored} channels; expected {channels} (a depth map is a 1-channel 'Pf' file)", 1)
    if expected_shape is not None and (height, width) != tuple(expected_shape):
        raise DataError(path, f"is {height}x{width} (HxW), expected {expected_shape[0]}x{expected_shape[1]}")
    with open(path, "rb") as f:
        lines = [f.readline() for _ in range(3)]
        size = f.seek(0, 2)
    try:
        scale = float(lines[2])
    except ValueError:
        raise DataError(path, f"expected a scale (negative = little endian), found {lines[2].strip()!r}", 3) from None
    if scale == 0 or not math.isfinite(scale):
        raise DataError(path, f"scale must be non-zero and finite, found {scale}", 3)
    header_bytes = sum(len(line) for line in lines)
    need = height * width * stored * 4
    if size - header_bytes != need:
        what = "truncated" if size - header_bytes < need else "too long"
        raise DataError(
            path, f"{what}: {width}x{height}x{stored} float32 needs {need} bytes, found {size - header_bytes}"
        )
    return height, width, stored
