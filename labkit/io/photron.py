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
over-long `.mraw` is an error, never a partial result). Raw/Bayer exports return the CFA plane unless a CFA phase is given
(`cfa="RGGB"` etc.), in which case frames are demosaiced to RGB with OpenCV.
"""

from __future__ import annotations

import abc
import builtins
import os
import re
import stat
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import PhotronFormatError
from . import mraw_codec
from .cih import PhotronHeader, read_header

#: CFA phases (colour of the top-left 2x2 block, row-major) -> name of the OpenCV demosaic code
#: giving RGB (a name: cv2 is imported only when a frame is demosaiced or an image read, which
#: keeps a mono reader's start-up short).
#: OpenCV names Bayer codes after the second row's pattern, hence the apparent swap; the mapping is
#: pinned by tests/test_photron.py::test_demosaic_phases.
CFA_CODES = {
    "RGGB": "COLOR_BayerBG2RGB",
    "BGGR": "COLOR_BayerRG2RGB",
    "GRBG": "COLOR_BayerGB2RGB",
    "GBRG": "COLOR_BayerGR2RGB",
}

# 8 MiB of decoded frames per block: cache-sized blocks read fastest (benchmarks/bench_photron.py,
# figures in BENCHMARKS.md)
DEFAULT_CHUNK_BYTES = 8 * 2**20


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


class Recording(abc.ABC):
    """One Photron export: a header and lazily decoded frames.

    Use `open()` rather than constructing this directly.
    """

    def __init__(self, header: PhotronHeader, header_path: Path, cfa: str | None = None):
        self.header = header
        self.header_path = header_path
        if cfa is not None:
            cfa = cfa.upper()
            if cfa not in CFA_CODES:
                raise PhotronFormatError(f"CFA phase {cfa!r} is not one of {sorted(CFA_CODES)}")
            if header.color not in ("Raw", "Bayer"):
                raise PhotronFormatError(
                    f"{header_path}: a CFA phase was given but the export's colour type is {header.color!r}; "
                    "only Raw/Bayer exports are demosaiced")
        self.cfa = cfa

    # -- shape ------------------------------------------------------------
    def __len__(self) -> int:
        return self.header.frames

    @property
    def frame_shape(self) -> tuple[int, ...]:
        h = self.header
        return (h.height, h.width, 3) if (h.color == "Color" or self.cfa) else (h.height, h.width)

    @property
    @abc.abstractmethod
    def files(self) -> list[Path]:
        """Every file that makes up the export (header first)."""

    def __repr__(self) -> str:
        h = self.header
        return (f"<Recording {self.header_path.name}: {h.frames} x {h.width}x{h.height} {h.color} "
                f"{h.bit_depth}-bit @ {h.fps:g} fps>")

    # -- access -----------------------------------------------------------
    def __getitem__(self, key):
        n = len(self)
        if isinstance(key, (int, np.integer)):
            i = int(key) + n if key < 0 else int(key)
            if not 0 <= i < n:
                raise IndexError(f"frame {key} out of range for {n} frames")
            return self._read(i, i + 1)[0]
        if isinstance(key, slice):
            start, stop, step = key.indices(n)
            if step == 1:
                return self._read(start, max(start, stop))
            idx = range(start, stop, step)
            out = np.empty((len(idx),) + self.frame_shape, np.uint16)
            for k, i in enumerate(idx):
                out[k] = self._read(i, i + 1)[0]
            return out
        raise TypeError(f"frames are indexed by int or slice, not {type(key).__name__}")

    def iter_chunks(self, frames: int | None = None, max_bytes: int = DEFAULT_CHUNK_BYTES,
                    reuse: bool = False) -> Iterator[tuple[int, np.ndarray]]:
        """Yield (first index, (k, H, W[, 3]) uint16 block) over the whole recording.

        Memory stays bounded by one block: `frames` per block, or as many as fit in `max_bytes`
        of decoded uint16 data. `reuse=True` decodes each block into the previous one's memory
        (fresh allocations cost a page fault per 4 KiB, a third of the decode time here): then
        keep nothing of a block, not even a view, past the next step; copy what you keep.
        """
        if frames is None:
            frames = max(1, max_bytes // (int(np.prod(self.frame_shape)) * 2))
        spare = None
        for start in range(0, len(self), frames):
            block = self._read(start, min(len(self), start + frames), out=spare)
            yield start, block
            spare = block if reuse and block.flags.c_contiguous else None
            del block

    @abc.abstractmethod
    def _read(self, a: int, b: int, out: np.ndarray | None = None) -> np.ndarray:
        """Decode frames a..b-1 into a (b-a, *frame_shape) uint16 array (into `out` if it fits)."""

    def _demosaic(self, planes: np.ndarray) -> np.ndarray:
        if not self.cfa:
            return planes
        import cv2

        out = np.empty(planes.shape + (3,), np.uint16)
        code = getattr(cv2, CFA_CODES[self.cfa])
        for k, plane in enumerate(planes):
            cv2.cvtColor(plane, code, dst=out[k])
        return out


class MrawRecording(Recording):
    """An export whose frames live in one `.mraw` file."""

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
        """One image file as a frame of `frame_shape`, or a PhotronFormatError naming the file."""
        import cv2

        h = self.header
        try:
            regular = stat.S_ISREG(os.stat(p).st_mode)
        except OSError as exc:
            raise PhotronFormatError(f"{p}: cannot read image ({exc.strerror})") from None
        if not regular:  # a FIFO would block the decoder forever
            raise PhotronFormatError(f"{p}: is not a regular file; expected an image of the sequence")
        from .images import image_header  # (images builds on this module)

        w, hh, _ = image_header(p, PhotronFormatError)  # sizes from the header, before any decoding
        if (hh, w) != (h.height, h.width):
            raise PhotronFormatError(f"{p}: image is {w}x{hh}, header says {h.width}x{h.height}")
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise PhotronFormatError(f"{p}: image cannot be decoded")
        if img.ndim == 3 and img.shape[2] in (3, 4):
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB if img.shape[2] == 3 else cv2.COLOR_BGRA2RGB)
        if img.shape[:2] != (h.height, h.width):
            raise PhotronFormatError(f"{p}: image is {img.shape[1]}x{img.shape[0]}, header says {h.width}x{h.height}")
        channels = 1 if img.ndim == 2 else img.shape[2]
        if channels != h.channels:
            raise PhotronFormatError(
                f"{p}: image has {channels} channel(s), but the header's colour type {h.color!r} means "
                f"{h.channels}")
        if img.dtype not in (np.uint8, np.uint16):
            raise PhotronFormatError(f"{p}: image samples are {img.dtype}, expected 8- or 16-bit unsigned integers")
        if self.cfa:
            img = self._demosaic(img[None].astype(np.uint16))[0]
        return img


def open(path: str | Path, cfa: str | None = None) -> Recording:  # noqa: A001 - mirrors io.open
    """Open a Photron export for lazy reading.

    Parameters
    ----------
    path : str or Path
        The `.cih`/`.cihx` header, the `.mraw`, or a folder holding exactly one export (a folder
        of numbered frames without a header opens as `labkit.io.images.open(folder)`).
    cfa : {"RGGB", "BGGR", "GRBG", "GBRG"}, optional
        CFA phase of a Raw/Bayer export; given, frames are demosaiced to (H, W, 3) RGB. It is a
        property of the camera (a rig setting); left out, the raw CFA plane is returned as (H, W).

    Raises
    ------
    PhotronFormatError
        A partner file is missing, the header cannot be parsed, or the data size disagrees.
    """
    p = Path(path)
    if p.is_dir() and not any(q.suffix.lower() in (".cih", ".cihx") for q in p.iterdir()):
        from . import images  # a folder of numbered frames (fps from its sidecar): labkit.io.images

        return images.open(p)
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


from .photron_write import MrawWriter, write, write_sequence  # noqa: E402  (one namespace for users)

__all__ = ["open", "Recording", "MrawRecording", "SequenceRecording", "PhotronHeader", "read_header",
           "MrawWriter", "write", "write_sequence", "cfa_check", "CFA_CODES"]
