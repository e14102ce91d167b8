"""One image file as a camera frame: its header (size, channels, bits) read without decoding, a
check that the file is complete, and checked decoding to uint8/uint16.

Shared by every reader of image files (Photron image-sequence exports, image folders, TIFF
stacks), so that each checks a frame the same way before it is used:

    info = imagefile.probe(path)          # ImageInfo(width, height, channels, bits) from the header
    imagefile.check_complete(path)        # a truncated JPEG/PNG/BMP/TIFF is refused by name
    img = imagefile.decode(path)          # (H, W) or (H, W, 3) uint8/uint16, RGB order

Facts this rests on: a JPEG ends with the EOI marker FF D9, which cannot occur inside its
entropy-coded data (an FF there is always followed by 00 or a restart marker); a PNG ends with
its IEND chunk; an uncompressed BMP holds its pixel rows after `bfOffBits`; a TIFF names each
strip's (or tile's) offset and byte count. OpenCV decodes a truncated JPEG without an error,
filling the missing rows with grey, hence the explicit check.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import RecordingError

#: the largest frame read (pixels): a header claiming more is refused before anything is decoded
#: (a crafted 10^4 x 10^4 PNG of a few kB would otherwise take 0.6 GB to decode); high-speed
#: cameras record up to a few megapixels
MAX_FRAME_PIXELS = 64_000_000
EXTENSIONS = {".tif": "Tiff", ".tiff": "Tiff", ".png": "Png", ".jpg": "Jpeg", ".jpeg": "Jpeg", ".bmp": "Bmp"}
_TOO_BIG = f"frames up to {MAX_FRAME_PIXELS / 1e6:.0f} MP are read (labkit.io.imagefile.MAX_FRAME_PIXELS)"


@dataclass(frozen=True)
class ImageInfo:
    """What an image file's header says: width and height (px), channels once decoded (1 mono,
    3 colour: palette, RGB and RGBA all decode to 3) and stored bits per sample (8 or 16)."""

    width: int
    height: int
    channels: int
    bits: int

    def describe(self) -> str:
        return f"{self.width}x{self.height} px, {'mono' if self.channels == 1 else 'colour'}, {self.bits}-bit"


def probe(p: Path, error=RecordingError) -> ImageInfo:
    """The header of one image file, without decoding its pixels.

    Refused (`error`, naming the file): a file Pillow cannot read, a frame over MAX_FRAME_PIXELS,
    sample formats labkit does not read (1-bit, 32-bit, floating point, two-channel TIFF).
    """
    import warnings

    from PIL import Image

    try:
        with warnings.catch_warnings():
            # a damaged file makes Pillow warn (bomb sizes, corrupt EXIF, tags beyond the file):
            # what is wrong with it is said once, by the checks here
            warnings.simplefilter("ignore")
            with Image.open(p) as im:
                w, h, mode, fmt = im.size[0], im.size[1], im.mode, (im.format or "")
                tags = dict(im.tag_v2) if fmt == "TIFF" else {}
    except Image.DecompressionBombError:
        raise error(f"{p}: header claims a frame of more than {Image.MAX_IMAGE_PIXELS * 2 / 1e6:.0f} MP; "
                    f"{_TOO_BIG}") from None
    except Exception as exc:  # Pillow raises many kinds for a broken file
        raise error(f"{p}: not a readable image ({' '.join(str(exc).split())})") from None
    if w * h > MAX_FRAME_PIXELS:
        raise error(f"{p}: header claims a {w}x{h} px frame ({w * h / 1e6:.0f} MP); {_TOO_BIG}")
    if fmt == "PNG":
        with open(p, "rb") as f:
            ihdr = f.read(26)
        depth, ctype = ihdr[24], ihdr[25]
        channels, bits = (1 if ctype == 0 else 3), (8 if ctype == 3 else depth)
    elif fmt == "TIFF":
        spp = int(tags.get(277, 1))
        bps = tags.get(258, 1)
        bps = int(bps[0] if isinstance(bps, tuple) else bps)
        sample_format = tags.get(339, 1)
        sample_format = int(sample_format[0] if isinstance(sample_format, tuple) else sample_format)
        if sample_format != 1 or spp == 2 or spp > 4:
            kind = {2: "signed", 3: "floating point"}.get(sample_format, f"{spp} per pixel")
            raise error(f"{p}: TIFF samples are {kind}; expected 1 (mono), 3 (RGB) or 4 (RGBA) unsigned "
                        "integers")
        channels, bits = (1 if spp == 1 and mode != "P" else 3), (8 if mode == "P" else bps)
    else:  # JPEG, BMP: 8 bits per sample; channels from Pillow's mode
        channels, bits = (1 if mode in ("L", "1") else 3), 8
        if mode == "1":
            bits = 1
    if bits not in (8, 16):
        raise error(f"{p}: {bits}-bit samples; expected 8- or 16-bit images")
    return ImageInfo(w, h, channels, bits)


def check_complete(p: Path, error=RecordingError) -> None:
    """Refuse a truncated image file by name (see the module docstring for what is checked)."""
    try:
        size = p.stat().st_size
        with open(p, "rb") as f:
            head = f.read(64)
            f.seek(max(0, size - 1024))
            tail = f.read()
    except OSError as exc:
        raise error(f"{p}: cannot read image ({exc.strerror or exc})") from None
    short = f"{p}: image file is truncated"
    if head[:2] == b"\xff\xd8":
        if b"\xff\xd9" not in tail.rstrip(b"\x00"):  # padding after EOI is tolerated
            raise error(f"{short} (no JPEG end marker)")
    elif head[:8] == b"\x89PNG\r\n\x1a\n":
        if b"IEND" not in tail[-64:]:
            raise error(f"{short} (no PNG IEND chunk)")
    elif head[:2] == b"BM" and len(head) >= 34:
        off, = struct.unpack_from("<I", head, 10)
        width, height, _, bpp, comp, image_size = struct.unpack_from("<iiHHII", head, 18)
        need = off + (((abs(width) * bpp + 31) // 32) * 4 * abs(height) if comp == 0 else image_size)
        if size < need:
            raise error(f"{short} ({size} bytes; its header needs {need})")
    elif head[:4] in (b"II*\x00", b"MM\x00*"):
        _check_tiff(p, size, error, short)


def _check_tiff(p: Path, size: int, error, short: str) -> None:
    import warnings

    from PIL import Image

    try:
        with warnings.catch_warnings(), Image.open(p) as im:
            warnings.simplefilter("ignore")
            tags = im.tag_v2
            offsets = tags.get(273) or tags.get(324) or ()
            counts = tags.get(279) or tags.get(325) or ()
    except Exception as exc:
        raise error(f"{p}: not a readable TIFF ({' '.join(str(exc).split())})") from None
    offsets = offsets if isinstance(offsets, tuple) else (offsets,)
    counts = counts if isinstance(counts, tuple) else (counts,)
    ends = [int(o) + int(c) for o, c in zip(offsets, counts)]
    if ends and max(ends) > size:
        raise error(f"{short} ({size} bytes; its strips reach byte {max(ends)})")


def decode(p: Path, error=RecordingError) -> np.ndarray:
    """Decode one image file to (H, W) or (H, W, 3) uint8/uint16 in RGB order (alpha dropped)."""
    import cv2

    try:
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        raise error(f"{p}: image cannot be decoded ({str(exc).strip().splitlines()[-1]})") from None
    if img is None:
        raise error(f"{p}: image cannot be decoded")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    elif img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB if img.shape[2] == 3 else cv2.COLOR_BGRA2RGB)
    if img.dtype not in (np.uint8, np.uint16):
        raise error(f"{p}: {img.dtype} pixels; expected 8- or 16-bit integers")
    return img


def decode_checked(p: Path, expect: ImageInfo, error=RecordingError, what: str = "the recording") -> np.ndarray:
    """`decode(p)` after its header and completeness are checked against `expect`: a frame that
    differs from its recording (size, channels, bits) is refused by name before it is decoded."""
    info = probe(p, error)
    if (info.width, info.height) != (expect.width, expect.height):
        raise error(f"{p}: frame is {info.width}x{info.height} px, {what} is {expect.width}x{expect.height}")
    if info.bits != expect.bits:
        raise error(f"{p}: frame is {info.bits}-bit, {what} is {expect.bits}-bit")
    if info.channels != expect.channels:
        raise error(f"{p}: frame is {'mono' if info.channels == 1 else 'colour'}, {what} is "
                    f"{'mono' if expect.channels == 1 else 'colour'}")
    check_complete(p, error)
    img = decode(p, error)
    channels = 1 if img.ndim == 2 else img.shape[2]
    if img.shape[:2] != (expect.height, expect.width) or channels != expect.channels \
            or img.itemsize * 8 != expect.bits:
        raise error(f"{p}: decodes to {img.shape} {img.dtype}, its header said {info.describe()}")
    return img


def significant_bits(samples: list[np.ndarray], stored: int) -> tuple[int, str]:
    """(significant bits, side) of integer samples stored in `stored` bits: 8 for 8-bit data;
    for 16-bit data 10, 12, 14 or 16 from the largest value, or "Higher" when every non-zero
    value is a multiple of 2^k (the data sit in the upper bits)."""
    if stored == 8:
        return 8, "Lower"
    vals = np.concatenate([np.asarray(s).ravel() for s in samples])
    nz = vals[vals > 0]
    if len(nz):
        for k in (6, 4, 2):
            if not np.any(nz % (1 << k)):
                return stored - k, "Higher"
    top = int(vals.max()) if len(vals) else 0
    need = max(1, math.ceil(math.log2(top + 1)))
    for b in (10, 12, 14, 16):
        if need <= b:
            return b, "Lower"
    return 16, "Lower"


def check_bits(img: np.ndarray, bits: int, side: str, where: str, error=RecordingError) -> None:
    """Refuse a frame whose values do not fit the recording's significant bits (by name)."""
    stored = img.itemsize * 8
    if bits >= stored:
        return
    if side == "Higher":
        if np.any(img % (1 << (stored - bits))):
            raise error(f"{where}: values are not multiples of {1 << (stored - bits)}, but the recording "
                        f"keeps {bits} significant bits in the upper bits")
    elif int(img.max(initial=0)) >= 1 << bits:
        raise error(f"{where}: value {int(img.max())} does not fit the recording's {bits} significant bits "
                    f"(give the bit depth, e.g. --bits 16, if the frames really use more)")
