"""Folders of numbered image frames (TIFF, PNG, JPEG, BMP) as recordings, like a Photron export.

    rec = images.open("run7/", fps=20538, mm_per_px=0.00413)
    len(rec), rec.header.fps, rec.mm_per_px
    frame = rec[0]                            # (H, W) or (H, W, 3) uint16 counts
    for start, block in rec.iter_chunks():    # every reader: labkit.io.recording.Recording
        ...

Frames are the image files of the folder whose names end in a number (`drop_0001.tif`,
`img7.png`, ...), in natural order of that number; all must share one prefix and extension
(another set of numbered files makes the folder ambiguous: name the prefix). The numbers must
step evenly (every frame, or every k-th: then give the effective frame rate); a gap, which would
shift the time of every later frame, is refused. Unnumbered files are ignored. 8- and 16-bit, mono and colour are read with OpenCV; colour files whose three
channels are equal everywhere (a mono camera saved as RGB, common for JPEG) are read as mono.
Every file's header (size, channels, bits per sample) is checked against the first at open
time, without decoding (`labkit.io.imagefile.probe`): a folder that mixes sizes, depths or
channel counts is refused naming the first file that differs. The significant bits of 16-bit
data are estimated from a few frames (10, 12, 14 or 16; "Higher"-side data, a multiple of 2^k
everywhere, is recognised) unless given; every frame read is then checked against them, against
its header, for completeness (a truncated file is refused by frame number) and, for colour files
read as mono, for equal channels.

An image folder has no frame rate or pixel scale of its own: give `fps` (and `mm_per_px`), or
write them once with `write_sidecar` (`labkit session ingest --fps ... --mm-per-px ...` does),
like the `.cih` the camera software writes beside an image-sequence export. The sidecar
`labkit_images.json` is then part of the recording's files (its checksum guards the settings).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import RecordingError
from . import imagefile, recording
from .imagefile import EXTENSIONS, MAX_FRAME_PIXELS, ImageInfo, significant_bits  # noqa: F401 (API)
from .recording import Recording, RecordingHeader

SIDECAR = "labkit_images.json"
MAX_SIDECAR_BYTES = recording.MAX_SETTINGS_BYTES
_NUMBERED = re.compile(r"^(.*?)(\d+)$")


class ImageFolderError(RecordingError):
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
    nums = sorted(n for n, _ in items)
    if len(set(nums)) != len(nums):
        raise ImageFolderError(f"{folder}: two frames carry the same number (e.g. 'img01' and 'img1')")
    steps = {b - a for a, b in zip(nums, nums[1:])}
    if len(steps) > 1:  # frame k is taken at k / fps: a lost frame would shift every later time
        step = min(steps)
        a, b = next((a, b) for a, b in zip(nums, nums[1:]) if b - a != step)
        raise ImageFolderError(f"{folder}: frame numbers jump from {a} to {b} where the others step by {step}; "
                               "a frame is missing (frames are timed by their position: restore it, or "
                               "renumber the frames)")
    return [p for _, p in sorted(items)]


def image_header(p: Path, error=None) -> tuple[int, int, int, int]:
    """(width, height, channels, bits) of one image file from its header, without decoding it
    (`labkit.io.imagefile.probe`; refused with `error`, default ImageFolderError)."""
    i = imagefile.probe(p, error or ImageFolderError)
    return i.width, i.height, i.channels, i.bits


def _headers(paths: list[Path]) -> ImageInfo:
    """The first file's header; every other file must match it (headers only, nothing decoded)."""
    first = None
    for i, p in enumerate(paths):
        try:
            info = imagefile.probe(p, ImageFolderError)
        except ImageFolderError as exc:
            raise ImageFolderError(f"frame {i}: {exc}") from None
        if first is None:
            first = info
        elif info != first:
            raise ImageFolderError(f"frame {i}: {p}: frame is {info.describe()}, but {paths[0].name} is "
                                   f"{first.describe()}; all frames of a recording must have one size, depth and "
                                   "channel count")
    return first


def _decode(p: Path, info: ImageInfo, index: int) -> np.ndarray:
    try:
        return imagefile.decode_checked(p, info, ImageFolderError, what="the folder's first frame")
    except ImageFolderError as exc:
        raise ImageFolderError(f"frame {index}: {exc}") from None


def read_sidecar(folder: Path) -> dict:
    """The folder's labkit_images.json as a dict ({} when it has none)."""
    return recording.read_settings(Path(folder) / SIDECAR, "image-folder settings file", ImageFolderError)


def write_sidecar(folder: str | Path, fps: float, mm_per_px: float | None = None, **extra) -> Path:
    """Store an image folder's frame rate and pixel scale beside its frames (atomically)."""
    folder = Path(folder)
    _check_positive("fps", fps, folder)
    if mm_per_px is not None:
        _check_positive("mm_per_px", mm_per_px, folder)
    d = {"fps": float(fps), "mm_per_px": None if mm_per_px is None else float(mm_per_px), **extra}
    return recording.write_settings(folder / SIDECAR, d, ImageFolderError)


def _check_positive(name, v, where):
    try:
        recording.check_positive(name, v, where)
    except RecordingError as exc:
        raise ImageFolderError(str(exc)) from None


class ImageFolderRecording(Recording):
    """A folder of numbered frames; see the module docstring. Use `open()`."""

    format = "image-folder"

    def __init__(self, folder: Path, paths: list[Path], header: RecordingHeader, info: ImageInfo,
                 mono_from_rgb: bool, mm_per_px: float | None, sidecar: Path | None):
        super().__init__(header, folder)
        self.frame_paths = paths
        self.mm_per_px = mm_per_px
        self._info = info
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
        h = self.header
        res = np.empty((max(0, b - a),) + self.frame_shape, np.uint16)
        for k, p in enumerate(self.frame_paths[a:b]):
            img = _decode(p, self._info, a + k)
            if self._mono_from_rgb:
                if np.abs(img.astype(np.int32) - img[..., :1]).max() > 2:
                    raise ImageFolderError(f"frame {a + k}: {p}: colour frame in a folder read as mono (the "
                                           "frames probed at open had equal channels); the folder mixes them")
                img = img[..., 0]
            imagefile.check_bits(img, h.effective_bit_depth, h.effective_bit_side, f"frame {a + k}: {p}",
                                 ImageFolderError)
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
    paths = numbered_frames(folder, prefix)
    if fps is None:
        raise ImageFolderError(f"{folder}: an image folder has no frame rate; give it (--fps) or write "
                               f"{SIDECAR} with 'labkit session ingest ... --fps'")
    _check_positive("fps", fps, folder)
    if mm_per_px is not None:
        _check_positive("mm_per_px", mm_per_px, folder)
    info = _headers(paths)
    picks = sorted({0, len(paths) // 2, len(paths) - 1})
    probe = [_decode(paths[i], info, i) for i in picks]
    stored = info.bits
    colour = info.channels == 3
    mono_from_rgb = colour and all(np.abs(p.astype(np.int32) - p[..., :1]).max() <= 2 for p in probe)
    if mono_from_rgb:
        colour = False
        probe = [p[..., 0] for p in probe]
    if bits is None:
        eff, side_bits = significant_bits(probe, stored)
    else:
        if isinstance(bits, bool) or not 1 <= int(bits) <= stored:
            raise ImageFolderError(f"{folder}: bits={bits} does not fit the {stored}-bit files")
        eff, side_bits = int(bits), "Lower"
    fmt = EXTENSIONS[paths[0].suffix.lower()]
    header = RecordingHeader(width=info.width, height=info.height, frames=len(paths),
                             bit_depth=stored * (3 if colour else 1),
                             color="Color" if colour else "Mono", effective_bit_depth=eff,
                             effective_bit_side=side_bits, fps=float(fps), file_format=fmt,
                             camera="image folder", source=str(folder),
                             extra={"mm_per_px": mm_per_px, "prefix": _NUMBERED.match(paths[0].stem).group(1),
                                    "mono_from_rgb": mono_from_rgb})
    sidecar = folder / SIDECAR if (folder / SIDECAR).exists() else None
    return ImageFolderRecording(folder, paths, header, info, mono_from_rgb, mm_per_px, sidecar)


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


def _claims(p: Path) -> bool:
    """A folder without a Photron header (a folder of numbered frames, or one that should be)."""
    return p.is_dir() and not any(q.suffix.lower() in (".cih", ".cihx") for q in p.iterdir())


def _find(folder: Path) -> list[Path]:
    """Image folders inside a camera's export folder: its subfolders of numbered frames."""
    return sorted(q for q in folder.iterdir() if not q.name.startswith(".") and is_image_folder(q))


def _store_settings(folder: Path, fps: float | None, mm_per_px: float | None) -> Path:
    side = read_sidecar(folder)
    fps = fps if fps is not None else side.get("fps")
    if fps is None:
        raise ImageFolderError(f"{folder}: an image folder needs its frame rate: give --fps")
    mm = mm_per_px if mm_per_px is not None else side.get("mm_per_px")
    open(folder, fps, mm)  # refuse before writing anything
    return write_sidecar(folder, fps, mm)


READER = recording.register(recording.Reader(
    name="image-folder", description="folders of numbered TIFF/PNG/JPEG/BMP frames",
    claims=_claims, open=open, find=_find, options=frozenset({"fps", "mm_per_px", "prefix", "bits"}),
    store_settings=_store_settings))
