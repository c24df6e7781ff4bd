"""What an encoded frame claims to be, read from its header before anything is decoded.

A 2.6 MB PNG can say it is 30000 x 30000 pixels; decoding it first costs seconds and gigabytes.
``read_header`` looks only at the bytes that state the format, size, channels and bit depth, so
the session can refuse what does not fit before ``cv2.imdecode`` runs.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # colour type -> channels (3 = palette)
# JPEG start-of-frame markers (baseline, extended, progressive, lossless, arithmetic ...); not DHT, JPG, DAC
JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


class HeaderError(ValueError):
    """The bytes are not a JPEG or PNG image this service can read; the message says why."""


@dataclass(frozen=True)
class ImageHeader:
    format: str
    """"jpeg" or "png"."""
    width: int
    height: int
    channels: int
    bit_depth: int


def read_header(data: bytes) -> ImageHeader:
    if len(data) == 0:
        raise HeaderError("empty message: send one JPEG or PNG image per binary message")
    if data[:8] == PNG_SIGNATURE:
        return _png(data)
    if data[:2] == b"\xff\xd8":
        return _jpeg(data)
    raise HeaderError(
        f"not a JPEG or PNG image (first bytes {data[:4].hex()}): send one JPEG or PNG per binary message"
    )


def _png(data: bytes) -> ImageHeader:
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise HeaderError("truncated PNG: no IHDR chunk")
    width, height, depth, colour = struct.unpack(">IIBB", data[16:26])
    if colour not in PNG_CHANNELS or depth not in (1, 2, 4, 8, 16):
        raise HeaderError(f"PNG with colour type {colour} and bit depth {depth} is not a valid PNG")
    if width == 0 or height == 0:
        raise HeaderError("PNG of zero size")
    return ImageHeader("png", width, height, PNG_CHANNELS[colour], depth)


def _jpeg(data: bytes) -> ImageHeader:
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise HeaderError("corrupt JPEG: expected a marker")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        if marker == 0xD9:
            break
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if length < 2:
            raise HeaderError("corrupt JPEG: a segment length under 2")
        if marker in JPEG_SOF:
            if i + 10 > n:
                break
            depth, height, width, channels = struct.unpack(">BHHB", data[i + 4 : i + 10])
            if width == 0 or height == 0:
                raise HeaderError("JPEG of zero size (or a height set later by DNL, which is not supported)")
            return ImageHeader("jpeg", width, height, channels, depth)
        if marker == 0xDA:  # start of scan before any frame header
            break
        i += 2 + length
    raise HeaderError("truncated or corrupt JPEG: no frame header (SOF) before the image data")
