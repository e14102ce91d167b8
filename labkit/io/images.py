"""Folders of numbered image frames (TIFF, PNG, JPEG, BMP) as recordings, like a Photron export.

    rec = images.open("run7/", fps=20538, mm_per_px=0.00413)
    len(rec), rec.header.fps, rec.mm_per_px
    frame = rec[0]                            # (H, W) or (H, W, 3) uint16 counts
    for start, block in rec.iter_chunks():    # the same interface as labkit.io.photron.open(...)
        ...

Frames are the image files of the folder whose names end in a number (`drop_0001.tif`,
`img7.png`, ...), in natural order of that number; all must share one prefix and extension
(another set of numbered files makes the folder ambiguous: name the prefix). Unnumbered files
are ignored. 8- and 16-bit, mono and colour are read with OpenCV; colour files whose three
channels are equal everywhere (a mono camera saved as RGB, common for JPEG) are read as mono.
Every file's size is checked against the first at open time (from the file headers, with
Pillow, without decoding). The significant bits of 16-bit data are estimated from a few frames
(10, 12, 14 or 16; "Higher"-side data, a multiple of 2^k everywhere, is recognised) unless given.

An image folder has no frame rate or pixel scale of its own: give `fps` (and `mm_per_px`), or
write them once with `write_sidecar` (`labkit session ingest --fps ... --mm-per-px ...` does),
like the `.cih` the camera software writes beside an image-sequence export. The sidecar
`labkit_images.json` is then part of the recording's files (its checksum guards the settings).
"""

from __future__ import annotations

import builtins
import json
import math
import os
import re
from pathlib import Path

import cv2
import numpy as np

from ..errors import PhotronFormatError
from .cih import PhotronHeader
from .photron import Recording

EXTENSIONS = {".tif": "Tiff", ".tiff": "Tiff", ".png": "Png", ".jpg": "Jpeg", ".jpeg": "Jpeg", ".bmp": "Bmp"}
SIDECAR = "labkit_images.json"
#: the largest frame read (pixels): a header claiming more is refused before anything is decoded
#: (a crafted 10^4 x 10^4 PNG of a few kB would otherwise take 0.6 GB to decode); high-speed
#: cameras record up to a few megapixels
MAX_FRAME_PIXELS = 64_000_000
_NUMBERED = re.compile(r"^(.*?)(\d+)$")


class ImageFolderError(PhotronFormatError):
    """An image folder cannot be read as a recording (no frames, mixed sizes, no frame rate, ...)."""


def numbered_frames(folder: str | Path, prefix: str | None = None) -> list[Path]:
    """The numbered image files of a folder, in natural order; see the module docstring."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ImageFolderError(f"{folder}: not a folder")
    groups: dict[tuple[str, str], list[tuple[int, Path]]] = {}
    for p in folder.iterdir():
        ext = p.suffix.lower()
        if ext not in EXTENSIONS or p.name.startswith(".") or not p.is_file():
            continue
        m = _NUMBERED.match(p.stem)
        if not m:
            continue
        key = (m.group(1), ".jpg" if ext == ".jpeg" else ".tif" if ext == ".tiff" else ext)
        groups.setdefault(key, []).append((int(m.group(2)), p))
    if prefix is not None:
        groups = {k: v for k, v in groups.items() if k[0] == prefix}
    if not groups:
        raise ImageFolderError(f"{folder}: no numbered TIFF/PNG/JPEG/BMP frames"
                               + (f" with prefix {prefix!r}" if prefix is not None else ""))
    if len(groups) > 1:
        names = ", ".join(f"{k[0] or '(none)'}NNN{k[1]} ({len(v)})" for k, v in sorted(groups.items()))
        raise ImageFolderError(f"{folder}: several sets of numbered frames ({names}); name the prefix of one")
    (_, items), = groups.items()
    nums = [n for n, _ in items]
    if len(set(nums)) != len(nums):
        raise ImageFolderError(f"{folder}: two frames carry the same number (e.g. 'img01' and 'img1')")
    return [p for _, p in sorted(items)]


def image_header(p: Path, error=None) -> tuple[int, int, str]:
    """(width, height, Pillow mode) of one image file from its header, without decoding it.

    A header claiming more than MAX_FRAME_PIXELS is refused (`error`, default ImageFolderError,
    naming the file); so is a file Pillow cannot read.
    """
    import warnings

    from PIL import Image

    error = error or ImageFolderError
    too_big = (f"frames up to {MAX_FRAME_PIXELS / 1e6:.0f} MP are read "
               "(labkit.io.images.MAX_FRAME_PIXELS)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # refused below anyway
            with Image.open(p) as im:
                w, h, mode = im.size[0], im.size[1], im.mode
    except Image.DecompressionBombError:
        raise error(f"{p}: header claims a frame of more than {Image.MAX_IMAGE_PIXELS * 2 / 1e6:.0f} MP; "
                    f"{too_big}") from None
    except Exception as exc:  # Pillow raises many kinds for a broken file
        raise error(f"{p}: not a readable image ({' '.join(str(exc).split())})") from None
    if w * h > MAX_FRAME_PIXELS:
        raise error(f"{p}: header claims a {w}x{h} px frame ({w * h / 1e6:.0f} MP); {too_big}")
    return w, h, mode


def _sizes(paths: list[Path]) -> tuple[int, int, str]:
    """(width, height, Pillow mode) of the first file; every file must match (headers only)."""
    first = None
    for p in paths:
        info = image_header(p)
        if first is None:
            first = info
        elif info[:2] != first[:2]:
            raise ImageFolderError(f"{p}: frame is {info[0]}x{info[1]} px, but {paths[0].name} is "
                                   f"{first[0]}x{first[1]}; all frames of a recording must have one size")
    return first


def _decode(p: Path) -> np.ndarray:
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImageFolderError(f"{p}: image cannot be decoded")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB if img.shape[2] == 3 else cv2.COLOR_BGRA2RGB)
    if img.dtype not in (np.uint8, np.uint16):
        raise ImageFolderError(f"{p}: {img.dtype} pixels; expected 8- or 16-bit integers")
    return img


def significant_bits(samples: list[np.ndarray], stored: int) -> tuple[int, str]:
    """(significant bits, side) of integer samples stored in `stored` bits."""
    if stored == 8:
        return 8, "Lower"
    vals = np.concatenate([np.asarray(s).ravel() for s in samples])
    nz = vals[vals > 0]
    if len(nz):
        for k in (6, 4, 2):  # all values multiples of 2^k: the data sit in the upper bits
            if not np.any(nz % (1 << k)):
                return stored - k, "Higher"
    top = int(vals.max()) if len(vals) else 0
    need = max(1, math.ceil(math.log2(top + 1)))
    for b in (10, 12, 14, 16):
        if need <= b:
            return b, "Lower"
    return 16, "Lower"


def read_sidecar(folder: Path) -> dict:
    p = Path(folder) / SIDECAR
    if not p.exists():
        return {}
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise ImageFolderError(f"{p}: not readable JSON ({exc})") from None
    if not isinstance(d, dict):
        raise ImageFolderError(f"{p}: expected a JSON object with fps, mm_per_px")
    return d


def write_sidecar(folder: str | Path, fps: float, mm_per_px: float | None = None, **extra) -> Path:
    """Store an image folder's frame rate and pixel scale beside its frames (atomically)."""
    folder = Path(folder)
    _check_positive("fps", fps, folder)
    if mm_per_px is not None:
        _check_positive("mm_per_px", mm_per_px, folder)
    d = {"fps": float(fps), "mm_per_px": None if mm_per_px is None else float(mm_per_px), **extra}
    target = folder / SIDECAR
    tmp = folder / f".{SIDECAR}.part"
    try:
        with builtins.open(tmp, "w") as f:  # this module's open() reads folders
            json.dump(d, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except OSError as exc:
        raise ImageFolderError(f"{target}: cannot write the folder's settings ({exc})") from None
    return target


def _check_positive(name, v, where):
    if v is None or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
        raise ImageFolderError(f"{where}: {name} must be a positive number, got {v!r}")


class ImageFolderRecording(Recording):
    """A folder of numbered frames; see the module docstring. Use `open()`."""

    def __init__(self, folder: Path, paths: list[Path], header: PhotronHeader, mono_from_rgb: bool,
                 mm_per_px: float | None, sidecar: Path | None):
        super().__init__(header, folder)
        self.frame_paths = paths
        self.mm_per_px = mm_per_px
        self._mono_from_rgb = mono_from_rgb
        self._sidecar = sidecar

    @property
    def files(self) -> list[Path]:
        return ([self._sidecar] if self._sidecar else []) + list(self.frame_paths)

    def __repr__(self) -> str:
        h = self.header
        return (f"<ImageFolderRecording {self.header_path.name}/: {h.frames} x {h.width}x{h.height} {h.color} "
                f"{h.file_format} {h.effective_bit_depth}-bit @ {h.fps:g} fps>")

    def _read(self, a: int, b: int, out: np.ndarray | None = None) -> np.ndarray:
        res = np.empty((max(0, b - a),) + self.frame_shape, np.uint16)
        for k, p in enumerate(self.frame_paths[a:b]):
            img = _decode(p)
            if self._mono_from_rgb and img.ndim == 3:
                img = img[..., 0]
            if img.shape != self.frame_shape:
                raise ImageFolderError(f"{p}: frame has shape {img.shape}, the recording {self.frame_shape}")
            res[k] = img
        return res


def open(folder: str | Path, fps: float | None = None, mm_per_px: float | None = None,  # noqa: A001
         prefix: str | None = None, bits: int | None = None) -> ImageFolderRecording:
    """Open a folder of numbered frames as a recording (see the module docstring).

    `fps` and `mm_per_px` default to the folder's sidecar; a missing frame rate is an error.
    `bits`: significant bits per channel (default: 8 for 8-bit files, estimated for 16-bit ones).
    """
    folder = Path(folder)
    side = read_sidecar(folder)
    fps = fps if fps is not None else side.get("fps")
    mm_per_px = mm_per_px if mm_per_px is not None else side.get("mm_per_px")
    prefix = prefix if prefix is not None else side.get("prefix")
    if fps is None:
        raise ImageFolderError(f"{folder}: an image folder has no frame rate; give it (--fps) or write "
                               f"{SIDECAR} with 'labkit session ingest ... --fps'")
    _check_positive("fps", fps, folder)
    if mm_per_px is not None:
        _check_positive("mm_per_px", mm_per_px, folder)
    paths = numbered_frames(folder, prefix)
    w, h, _ = _sizes(paths)
    probe = [_decode(paths[i]) for i in sorted({0, len(paths) // 2, len(paths) - 1})]
    stored = 8 if probe[0].dtype == np.uint8 else 16
    if any((p.dtype == np.uint8) != (stored == 8) for p in probe):
        raise ImageFolderError(f"{folder}: frames mix 8- and 16-bit files")
    colour = probe[0].ndim == 3
    mono_from_rgb = colour and all(p.ndim == 3 and np.abs(p.astype(np.int32) - p[..., :1]).max() <= 2
                                   for p in probe)
    if mono_from_rgb:
        colour = False
        probe = [p[..., 0] for p in probe]
    if bits is None:
        eff, side_bits = significant_bits(probe, stored)
    else:
        if not 1 <= int(bits) <= stored:
            raise ImageFolderError(f"{folder}: bits={bits} does not fit the {stored}-bit files")
        eff, side_bits = int(bits), "Lower"
    fmt = EXTENSIONS[paths[0].suffix.lower()]
    header = PhotronHeader(width=w, height=h, frames=len(paths), bit_depth=stored * (3 if colour else 1),
                           color="Color" if colour else "Mono", effective_bit_depth=eff,
                           effective_bit_side=side_bits, fps=float(fps), file_format=fmt,
                           camera="image folder", source=str(folder),
                           extra={"mm_per_px": mm_per_px, "prefix": _NUMBERED.match(paths[0].stem).group(1),
                                  "mono_from_rgb": mono_from_rgb})
    sidecar = folder / SIDECAR if (folder / SIDECAR).exists() else None
    return ImageFolderRecording(folder, paths, header, mono_from_rgb, mm_per_px, sidecar)


def is_image_folder(path: str | Path) -> bool:
    """A folder holding numbered frames and no Photron header."""
    p = Path(path)
    if not p.is_dir() or any(q.suffix.lower() in (".cih", ".cihx") for q in p.iterdir()):
        return False
    try:
        numbered_frames(p)
    except ImageFolderError:
        return False
    return True


def open_recording(path: str | Path, fps: float | None = None, mm_per_px: float | None = None, **kw) -> Recording:
    """A Photron export (header, .mraw, or a folder with one) or an image folder, opened alike."""
    from . import photron

    if Path(path).is_dir() and not any(q.suffix.lower() in (".cih", ".cihx") for q in Path(path).iterdir()):
        return open(path, fps, mm_per_px, **kw)
    return photron.open(path)
