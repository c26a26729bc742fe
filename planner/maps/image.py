"""Map images: PNG and PGM only, sized from their header before anything is decoded.

``image_header(data, where)`` reads the format and the declared width and height from the
first bytes (PNG's IHDR chunk, PGM's ``P5``/``P2`` header) without Pillow; anything else is a
``BadInput`` naming the format it looks like (BMP, GIF, TIFF, JPEG, WEBP, EPS, ...).
``check_pixels`` bounds the declared size by ``WorkBounds.max_map_pixels`` (what the map
pipeline's measured memory per pixel allows within ``WorkBounds.map_memory_mb``).
``decode_levels`` then decodes with Pillow's format list restricted to the one plugin the
header named (no other decoder, Ghostscript's among them, can run) into integer levels:
``uint8`` grey values (scale 1) or, for colour images, the ``uint16`` sum of the R, G and B
channels (scale 3: the value is ``levels / scale``, the channels' mean, as ``map_server``).
``read_map_file`` reads a file of a map (YAML, image, floor plan): a regular file only, its
size checked before it is read.
"""

from __future__ import annotations

import hashlib
import io
import os
import stat
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner.errors import BadInput, one_line
from planner.settings import BOUNDS

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PGM_MAGICS = (b"P5", b"P2")  # binary and plain PGM
PGM_HEADER_BYTES = 4096  # magic, width, height, maxval and comments must fit in this

# magic bytes of the formats Pillow (or a viewer) would read, to name them in the refusal
_OTHER_FORMATS: tuple[tuple[bytes, str], ...] = (
    (b"BM", "BMP"), (b"GIF8", "GIF"), (b"II*\x00", "TIFF"), (b"MM\x00*", "TIFF"), (b"\xff\xd8\xff", "JPEG"),
    (b"%!PS", "EPS (PostScript)"), (b"\xc5\xd0\xd3\xc6", "EPS (PostScript)"), (b"%PDF", "PDF"), (b"\x00\x00\x01\x00", "ICO"),
    (b"\x00\x00\x02\x00", "CUR"), (b"DDS ", "DDS"), (b"\x01\xda", "SGI"), (b"8BPS", "PSD"), (b"qoif", "QOI"),
    (b"\x00\x00\x00\x0cjP  ", "JPEG 2000"), (b"\xff\x4f\xff\x51", "JPEG 2000"), (b"P1", "PBM"), (b"P4", "PBM"),
    (b"P3", "PPM"), (b"P6", "PPM"), (b"Pf", "PFM"), (b"PF", "PFM"), (b"P7", "PAM"), (b"\x0a", "PCX"), (b"<", "SVG or XML"),
)


@dataclass(frozen=True)
class ImageHeader:
    """What an image's first bytes declare: ``format`` ("PNG" or "PGM"), ``width`` and
    ``height`` (pixels)."""

    format: str
    width: int
    height: int

    @property
    def pixels(self) -> int:
        return self.width * self.height


@dataclass(frozen=True, eq=False)
class Levels:
    """Decoded pixel values ``levels / scale`` (H, W): grey values (``uint8``, scale 1) or
    the sum of the three colour channels (``uint16``, scale 3); ``digest``: SHA-256 of the file."""

    levels: np.ndarray
    scale: int
    digest: str


def format_name(data: bytes) -> str:
    """The name of the image format ``data`` looks like, for a refusal ("GIF", "an unknown format")."""
    if data[4:12] in (b"ftypavif", b"ftypheic", b"ftypmif1"):
        return "AVIF/HEIF"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "WEBP"
    if data[-18:-2] == b"TRUEVISION-XFILE":
        return "TGA"
    for magic, name in _OTHER_FORMATS:
        if data.startswith(magic):
            return name
    return "an unknown format"


def image_header(data: bytes, where: str) -> ImageHeader:
    """The format and declared size of a PNG or PGM file's bytes, read from its header only;
    ``BadInput`` naming ``where`` and the format for anything else."""
    if data.startswith(PNG_SIGNATURE):
        if len(data) < 33 or data[12:16] != b"IHDR":
            raise BadInput(f"{where}: a PNG file without its IHDR header (truncated or corrupt)")
        width, height = struct.unpack(">II", data[16:24])
        return _sized(ImageHeader("PNG", width, height), where)
    if data[:2] in PGM_MAGICS:
        return _sized(_pgm_header(data, where), where)
    name = format_name(data)
    what = name if name.startswith("an ") else f"{'an' if name[0] in 'AEIO' else 'a'} {name} file"
    raise BadInput(f"{where} is not a readable image: {what}; a map image is a PNG or PGM file (docs/formats.md)")


def _sized(header: ImageHeader, where: str) -> ImageHeader:
    if header.width < 1 or header.height < 1:
        raise BadInput(f"{where}: the {header.format} header declares {header.width} x {header.height} pixels")
    return header


def _pgm_header(data: bytes, where: str) -> ImageHeader:
    """Width and height of a PGM header: magic, then width, height and maxval separated by
    whitespace, with ``#`` comments to the end of a line."""
    tokens: list[bytes] = []
    k, n = 2, min(len(data), PGM_HEADER_BYTES)
    while len(tokens) < 3:
        while k < n and data[k:k + 1].isspace():
            k += 1
        if k < n and data[k:k + 1] == b"#":
            while k < n and data[k:k + 1] not in (b"\n", b"\r"):
                k += 1
            continue
        start = k
        while k < n and not data[k:k + 1].isspace() and data[k:k + 1] != b"#":
            k += 1
        if start == k:
            raise BadInput(f"{where}: a PGM header without its width, height and maxval in its first {PGM_HEADER_BYTES} bytes")
        tokens.append(data[start:k])
    if not all(t.isdigit() and len(t) <= 9 for t in tokens):
        raise BadInput(f"{where}: a PGM header with width, height, maxval {b' '.join(tokens)[:40]!r}: expected whole numbers")
    width, height, maxval = (int(t) for t in tokens)
    if not 1 <= maxval <= 65535:
        raise BadInput(f"{where}: PGM maxval {maxval}: expected 1 to 65535")
    return ImageHeader("PGM", width, height)


def check_pixels(header: ImageHeader, where: str, max_pixels: int | None = None) -> None:
    """``BadInput`` when the declared size exceeds ``max_pixels`` (default
    ``WorkBounds.max_map_pixels``, what the map pipeline's memory per pixel allows)."""
    cap = BOUNDS.max_map_pixels if max_pixels is None else min(max_pixels, BOUNDS.max_map_pixels)
    if header.pixels > cap:
        raise BadInput(f"{where}: {header.width} x {header.height} pixels, more than {cap} "
                       f"(a map takes about {BOUNDS.map_bytes_per_pixel} bytes of memory per pixel to plan on; "
                       f"the bound is {BOUNDS.map_memory_mb} MB)")


def decode_levels(data: bytes, where: str, max_pixels: int | None = None) -> Levels:
    """The pixel levels of a PNG or PGM file's bytes (see the module): header first (format
    and size bounded), then Pillow restricted to that format's plugin."""
    from PIL import Image, UnidentifiedImageError

    header = image_header(data, where)
    check_pixels(header, where, max_pixels)
    plugin = "PNG" if header.format == "PNG" else "PPM"  # Pillow reads PGM with its PPM plugin
    try:
        with Image.open(io.BytesIO(data), formats=[plugin]) as img:
            if img.size != (header.width, header.height):
                raise BadInput(f"{where}: the header says {header.width} x {header.height} pixels, the image {img.size}")
            if img.mode in ("RGB", "RGBA", "P", "LA"):
                rgb = np.asarray(img.convert("RGB"), dtype=np.uint8)
                levels, scale = rgb.sum(axis=2, dtype=np.uint16), 3
                del rgb
            else:
                levels, scale = np.asarray(img.convert("L"), dtype=np.uint8), 1
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError, struct.error, Image.DecompressionBombError) as exc:
        raise BadInput(f"{where} is not a readable {header.format} image ({one_line(str(exc))[:120]})") from None
    return Levels(levels, scale, hashlib.sha256(data).hexdigest())


def read_map_file(path: Path, where: str, max_bytes: int) -> bytes:
    """The bytes of a map's file: a regular file (never a device, a pipe or a folder) of at
    most ``max_bytes``, its size checked before it is read; ``BadInput`` naming ``where``."""
    if "\x00" in str(path):
        raise BadInput(f"{where}: the path contains a NUL character")
    try:
        # non-blocking: opening a fifo must not wait for a writer (its type is refused below)
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        with os.fdopen(fd, "rb", buffering=0) as f:
            st = os.fstat(f.fileno())
            if not stat.S_ISREG(st.st_mode):
                raise BadInput(f"{where}: {path} is not a regular file")
            if st.st_size > max_bytes:
                raise BadInput(f"{where}: {path} is {st.st_size} bytes, more than the {max_bytes} a map file may have")
            data = f.read(min(st.st_size, max_bytes) + 1) or b""  # a read of n bytes allocates n first
    except OSError as exc:
        raise BadInput(f"{where}: cannot read {path}: {exc.strerror or exc}") from None
    if len(data) > max_bytes:  # grew while read
        raise BadInput(f"{where}: {path} is more than the {max_bytes} bytes a map file may have")
    return data


__all__ = ["ImageHeader", "Levels", "check_pixels", "decode_levels", "format_name", "image_header", "read_map_file"]
