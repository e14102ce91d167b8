"""Read Photron FASTCAM exports lazily: `.cih`/`.cihx` + `.mraw`, or an image-sequence export.

    rec = photron.open("drop_0001.cihx")      # or the .mraw, or a .cih of a TIFF sequence
    len(rec), rec.header.fps                  # frames, frames per second
    frame = rec[0]                            # (H, W) or (H, W, 3) uint16, camera counts
    block = rec[10:20]                        # (10, H, W[, 3]) uint16
    for start, block in rec.iter_chunks():    # bounded memory over the whole file
        ...

Frames are decoded on access: the requested bytes of the `.mraw` are read in ~1 MB pieces and
decoded as they arrive (`mraw_codec.unpack_file`; no map, no file handle kept open between
reads), so memory stays bounded by the block asked for, not by the file. Nothing is read at open
time except the header and the file sizes, which must match the header exactly (a truncated or
over-long `.mraw` is an error, never a partial result).

"Raw" and "Bayer" exports hold one value per pixel. "Raw" is Photron's word for sensor values
without image processing (`applyImageProc` 0): from a monochrome camera (a "-M" model, such as
the Nova S16 1100K-M of tests/data/photron/ball_12bit.cihx) these are plain mono intensities,
and pyMRAW reads every `.cihx` export as mono (H, W) frames; only a colour sensor's Raw export
is a Bayer plane. The header does not say which sensor it was, so frames are mono (H, W) unless
the rig gives the CFA phase (`cfa="RGGB"` etc.), which demosaics them to RGB with OpenCV.
Calibration follows the frames as read (`Recording.is_colour`): a Raw export without a CFA
phase is calibrated as mono. `cfa_check` measures whether a plane shows a colour filter.
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path

import numpy as np

from ..errors import PhotronFormatError
from . import imagefile, mraw_codec, recording
from .cih import PhotronHeader, read_header
from .recording import CFA_CODES, DEFAULT_CHUNK_BYTES, Recording  # noqa: F401 (part of this module's API)

def find_partner_files(path: str | Path) -> tuple[Path, Path | None]:
    """Resolve (header, mraw) from a path to either file of an export.

    Raises PhotronFormatError naming the missing file when a partner is absent. For an image
    sequence the mraw is None.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".mraw":
        if not path.exists():
            raise PhotronFormatError(f"{path}: file not found")
        for ext in (".cihx", ".cih"):
            cand = path.with_suffix(ext)
            if cand.exists():
                return cand, path
        raise PhotronFormatError(f"{path}: no header beside it (expected {path.with_suffix('.cihx').name} "
                                 f"or {path.with_suffix('.cih').name})")
    if suffix in (".cih", ".cihx"):
        if not path.exists():
            raise PhotronFormatError(f"{path}: header file not found")
        mraw = path.with_suffix(".mraw")
        return path, mraw if mraw.exists() else None
    if path.is_dir():
        headers = sorted(path.glob("*.cihx")) + sorted(path.glob("*.cih"))
        if len(headers) == 1:
            return find_partner_files(headers[0])
        raise PhotronFormatError(f"{path}: folder holds {len(headers)} Photron headers; name one")
    raise PhotronFormatError(f"{path}: not a Photron export (expected .cih, .cihx or .mraw)")


class MrawRecording(Recording):
    """An export whose frames live in one `.mraw` file."""

    format = "photron"

    def __init__(self, header: PhotronHeader, header_path: Path, mraw_path: Path, cfa: str | None = None):
        super().__init__(header, header_path, cfa)
        self.mraw_path = mraw_path
        expected = header.frames * header.frame_bytes
        try:
            st = mraw_path.stat()
        except OSError as exc:
            raise PhotronFormatError(f"{mraw_path}: cannot read frames file ({exc.strerror})") from None
        if not stat.S_ISREG(st.st_mode):
            raise PhotronFormatError(f"{mraw_path}: is not a regular file (a folder, pipe or device?); "
                                     "expected the export's frames")
        actual = st.st_size
        if actual != expected:
            kind = "truncated" if actual < expected else "longer than its header says"
            raise PhotronFormatError(
                f"{mraw_path}: file is {kind}: {actual} bytes, but totalFrame={header.frames} frames of "
                f"{header.width}x{header.height} at {header.bit_depth} bit need {expected} bytes")

    @property
    def files(self) -> list[Path]:
        return [self.header_path, self.mraw_path]

    def _read(self, a: int, b: int, out: np.ndarray | None = None) -> np.ndarray:
        h = self.header
        fb = h.frame_bytes
        if b <= a or h.frames == 0:
            return np.empty((0,) + self.frame_shape, np.uint16)
        count = (b - a) * h.width * h.height * h.channels
        flat = out.reshape(-1) if (out is not None and out.size == count and not self.cfa) else None
        try:
            values = mraw_codec.unpack_file(self.mraw_path, a * fb, (b - a) * fb, h.channel_bits, out=flat)
        except OSError as exc:
            raise PhotronFormatError(f"{self.mraw_path}: cannot read frames {a}..{b - 1} ({exc.strerror or exc})"
                                     ) from None
        if h.channels == 3:
            return values.reshape(b - a, h.height, h.width, 3)
        return self._demosaic(values.reshape(b - a, h.height, h.width))

    def close(self) -> None:
        """Nothing to release: no file stays open between reads (kept for callers that close)."""


class SequenceRecording(Recording):
    """An image-sequence export: one TIFF/PNG/BMP/JPEG per frame, numbered, beside its header."""

    format = "photron"

    def __init__(self, header: PhotronHeader, header_path: Path, cfa: str | None = None):
        super().__init__(header, header_path, cfa)
        self.frame_paths = self._find_frames()

    def _find_frames(self) -> list[Path]:
        stem = self.header_path.stem
        exts = {"tiff": (".tif", ".tiff"), "tif": (".tif", ".tiff"), "png": (".png",), "bmp": (".bmp",),
                "jpg": (".jpg", ".jpeg"), "jpeg": (".jpg", ".jpeg")}[self.header.file_format.lower()]
        pattern = re.compile(re.escape(stem) + r"[_-]?(\d+)$")
        numbered = []
        for p in self.header_path.parent.iterdir():
            m = pattern.match(p.stem)
            if m and p.suffix.lower() in exts:
                numbered.append((int(m.group(1)), p))
        numbered.sort()
        if len(numbered) != self.header.frames:
            raise PhotronFormatError(
                f"{self.header_path}: header says totalFrame={self.header.frames} but {len(numbered)} "
                f"{'/'.join(exts)} files named {stem}<number> are beside it")
        return [p for _, p in numbered]

    @property
    def files(self) -> list[Path]:
        return [self.header_path, *self.frame_paths]

    def _read(self, a: int, b: int, out: np.ndarray | None = None) -> np.ndarray:
        # each image is checked against the header before any block is allocated: a header
        # claiming huge frames must not cost memory before the first file contradicts it
        out = None
        for k, p in enumerate(self.frame_paths[a:b]):
            img = self._decode(p)
            if out is None:
                out = np.empty((b - a,) + self.frame_shape, np.uint16)
            out[k] = img
        return out if out is not None else np.empty((0,) + self.frame_shape, np.uint16)

    def _decode(self, p: Path) -> np.ndarray:
        """One image file as a frame of `frame_shape`, or a PhotronFormatError naming the file:
        its header (size, channels, bits) is checked against the export's before it is decoded,
        and a truncated file is refused."""
        h = self.header
        try:
            regular = stat.S_ISREG(os.stat(p).st_mode)
        except OSError as exc:
            raise PhotronFormatError(f"{p}: cannot read image ({exc.strerror})") from None
        if not regular:  # a FIFO would block the decoder forever
            raise PhotronFormatError(f"{p}: is not a regular file; expected an image of the sequence")
        info = imagefile.probe(p, PhotronFormatError)  # sizes from the header, before any decoding
        if (info.height, info.width) != (h.height, h.width):
            raise PhotronFormatError(f"{p}: image is {info.width}x{info.height}, header says {h.width}x{h.height}")
        if info.channels != h.channels:
            raise PhotronFormatError(
                f"{p}: image has {info.channels} channel(s), but the header's colour type {h.color!r} means "
                f"{h.channels}")
        imagefile.check_complete(p, PhotronFormatError)
        img = imagefile.decode(p, PhotronFormatError)
        if img.shape[:2] != (h.height, h.width):
            raise PhotronFormatError(f"{p}: image is {img.shape[1]}x{img.shape[0]}, header says {h.width}x{h.height}")
        channels = 1 if img.ndim == 2 else img.shape[2]
        if channels != h.channels:
            raise PhotronFormatError(
                f"{p}: image has {channels} channel(s), but the header's colour type {h.color!r} means "
                f"{h.channels}")
        if self.cfa:
            img = self._demosaic(img[None].astype(np.uint16))[0]
        return img


def open(path: str | Path, cfa: str | None = None) -> Recording:  # noqa: A001 - mirrors io.open
    """Open a Photron export for lazy reading.

    Parameters
    ----------
    path : str or Path
        The `.cih`/`.cihx` header, the `.mraw`, or a folder holding exactly one export. Other
        formats (image folders, TIFF stacks) open through `labkit.io.recording.open`.
    cfa : {"RGGB", "BGGR", "GRBG", "GBRG"}, optional
        CFA phase of a Raw/Bayer export; given, frames are demosaiced to (H, W, 3) RGB. It is a
        property of the camera (a rig setting); left out, the raw CFA plane is returned as (H, W).

    Raises
    ------
    PhotronFormatError
        A partner file is missing, the header cannot be parsed, or the data size disagrees.
    """
    header_path, mraw_path = find_partner_files(path)
    header = read_header(header_path)
    if header.is_sequence:
        return SequenceRecording(header, header_path, cfa)
    if mraw_path is None:
        raise PhotronFormatError(f"{header_path}: its frames file {header_path.with_suffix('.mraw').name} "
                                 "is missing")
    return MrawRecording(header, header_path, mraw_path, cfa)


def cfa_check(plane: np.ndarray) -> float:
    """How strongly a raw plane shows a 2x2 colour-filter pattern.

    Returns the spread of the four 2x2 phase means relative to the overall mean: near 0 for a mono
    sensor (the ball fixture gives < 0.02), clearly larger (> 0.1) for a Bayer sensor under a
    coloured scene. Use it to check a rig's `cfa` setting before demosaicing.
    """
    p = np.asarray(plane, np.float64)
    h, w = p.shape[0] // 2 * 2, p.shape[1] // 2 * 2
    means = [p[i:h:2, j:w:2].mean() for i in (0, 1) for j in (0, 1)]
    overall = float(np.mean(means))
    return float(np.ptp(means) / overall) if overall > 0 else 0.0


def find_headers(folder: str | Path) -> list[Path]:
    """Photron headers (.cihx preferred over .cih of the same name) in a folder, sorted by name."""
    by_stem: dict[str, Path] = {}
    for p in sorted(Path(folder).iterdir()):
        if p.suffix.lower() in (".cihx", ".cih") and not p.name.startswith("."):
            if p.stem not in by_stem or p.suffix.lower() == ".cihx":
                by_stem[p.stem] = p
    return [by_stem[k] for k in sorted(by_stem)]


def _claims(p: Path) -> bool:
    if p.suffix.lower() in (".cih", ".cihx", ".mraw"):
        return True
    return p.is_dir() and any(q.suffix.lower() in (".cih", ".cihx") for q in p.iterdir())


READER = recording.register(recording.Reader(
    name="photron", description="Photron exports (.cih/.cihx + .mraw, or an image-sequence export)",
    claims=_claims, open=open, find=find_headers, options=frozenset({"cfa"})))


from .photron_write import MrawWriter, write, write_sequence  # noqa: E402  (one namespace for users)

__all__ = ["open", "find_headers", "Recording", "MrawRecording", "SequenceRecording", "PhotronHeader", "read_header",
           "MrawWriter", "write", "write_sequence", "cfa_check", "CFA_CODES"]
