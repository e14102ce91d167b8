"""The reader interface every recording format implements, and the registry of readers.

    from labkit.io import recording
    rec = recording.open("drop_0001.cihx")    # a Photron export, an image folder, a TIFF stack...
    len(rec), rec.fps, rec.mm_per_px          # frames, frames/s, mm per pixel (None if unknown)
    frame = rec[0]                            # (H, W) or (H, W, 3) uint16 counts
    for start, block in rec.iter_chunks():    # bounded memory over the whole recording
        ...

A reader is registered under a name with `register(Reader(...))`: what it claims (a cheap test of
a path: suffix, folder contents), how it opens one, which keyword options it takes, and how it
lists the recordings inside a camera's export folder (for `session ingest/watch` and the protocol
runner). labkit's own readers (`labkit.io.photron`, `labkit.io.images`, `labkit.io.tiffstack`)
register themselves when imported; `BUILTIN_READERS` names them, and other packages add theirs
through the `labkit.readers` entry-point group (a module that calls `register` on import). No
reader imports another: what two formats share (one image file's header and checked decoding)
lives in `labkit.io.imagefile`.
"""

from __future__ import annotations

import abc
import builtins
import dataclasses
import importlib
import json
import math
import os
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from ..errors import RecordingError

#: Colour types as Photron writes them in `colorInfo/type` / "Color Type" (every reader uses them).
COLOR_TYPES = ("Mono", "Color", "Raw", "Bayer")
#: Bits per stored pixel value that labkit can decode, per colour type.
MONO_BITS = (8, 10, 12, 16)
COLOR_BITS = (24, 36, 48)  # interleaved RGB: 8/12/16 bit per channel
SEQUENCE_FORMATS = ("tiff", "tif", "png", "bmp", "jpg", "jpeg")
#: Bounds of the integer fields: no camera has a side over 2**16 px or more than 2**31 frames.
MAX_SIDE_PX = 2**16
MAX_FRAMES = 2**31

#: CFA phases (colour of the top-left 2x2 block, row-major) -> name of the OpenCV demosaic code
#: giving RGB (a name: cv2 is imported only when a frame is demosaiced, which keeps a mono
#: reader's start-up short). OpenCV names Bayer codes after the second row's pattern, hence the
#: apparent swap; pinned by tests/test_photron.py::test_demosaic_phases.
CFA_CODES = {
    "RGGB": "COLOR_BayerBG2RGB",
    "BGGR": "COLOR_BayerRG2RGB",
    "GRBG": "COLOR_BayerGB2RGB",
    "GBRG": "COLOR_BayerGR2RGB",
}

# 8 MiB of decoded frames per block: cache-sized blocks read fastest (benchmarks/bench_photron.py,
# figures in BENCHMARKS.md)
DEFAULT_CHUNK_BYTES = 8 * 2**20


@dataclasses.dataclass(frozen=True)
class RecordingHeader:
    """What a recording says about its frames (a Photron header, an image folder, a TIFF stack).

    Attributes
    ----------
    width, height : int
        Frame size in pixels.
    frames : int
        Number of frames in the export (`totalFrame`).
    bit_depth : int
        Bits per stored pixel: 8/10/12/16 for Mono/Raw/Bayer, 24/36/48 for Color (all channels).
    color : str
        One of "Mono", "Color" (interleaved RGB), "Raw" (unprocessed sensor values: a CFA plane only
        where the sensor has a colour filter, see `Recording.cfa`) or "Bayer" (one CFA plane).
    effective_bit_depth : int
        Significant bits per channel (e.g. 12 in a 16-bit export).
    effective_bit_side : str
        "Lower" or "Higher": where the significant bits sit in the stored value.
    fps : float
        Recording rate in frames per second.
    shutter_s : float
        Exposure time in seconds.
    start_frame : int
        Camera frame number of the first exported frame; negative means before the trigger.
    trigger_frame : int
        Camera frame number of the trigger (`correctTriggerFrame`, 0 when absent).
    trigger_mode : str
        Trigger mode as written by the camera software.
    file_format : str
        "Mraw", an image-sequence format ("Tiff", "Png", "Bmp", "Jpeg") or "TiffStack".
    camera : str
        Camera model (`deviceName` / "Camera Type").
    date, time : str
        Recording date and time as written in the header.
    source : str
        Path of the header file (or folder, or stack) it was read from ("" when built in memory).
    extra : dict
        Every other field of the header, flattened (XML paths joined with '/').
    """

    width: int
    height: int
    frames: int
    bit_depth: int
    color: str = "Mono"
    effective_bit_depth: int = 0
    effective_bit_side: str = "Lower"
    fps: float = 0.0
    shutter_s: float = 0.0
    start_frame: int = 0
    trigger_frame: int = 0
    trigger_mode: str = ""
    file_format: str = "Mraw"
    camera: str = ""
    date: str = ""
    time: str = ""
    source: str = ""
    extra: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self):
        where = self.source or "header"
        if self.color not in COLOR_TYPES:
            raise RecordingError(f"{where}: colour type {self.color!r} is not one of {COLOR_TYPES}")
        allowed = COLOR_BITS if self.color == "Color" else MONO_BITS
        if self.bit_depth not in allowed:
            raise RecordingError(
                f"{where}: bit depth {self.bit_depth} is not supported for colour type {self.color!r} "
                f"(expected one of {allowed})")
        for name in ("width", "height"):
            if getattr(self, name) <= 0:
                raise RecordingError(f"{where}: {name} must be positive, got {getattr(self, name)}")
        if self.frames < 0:
            raise RecordingError(f"{where}: frames must be >= 0, got {self.frames}")
        for name, top in (("width", MAX_SIDE_PX), ("height", MAX_SIDE_PX), ("frames", MAX_FRAMES)):
            if getattr(self, name) > top:
                raise RecordingError(f"{where}: {name} {getattr(self, name)} is larger than {top}")
        for name in ("start_frame", "trigger_frame"):
            if abs(getattr(self, name)) > MAX_FRAMES:
                raise RecordingError(f"{where}: {name} {getattr(self, name)} is outside +-{MAX_FRAMES}")
        for name, unit in (("fps", "frames/s"), ("shutter_s", "s")):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise RecordingError(f"{where}: {name} must be a finite number >= 0 {unit}, got {value}")
        if self.effective_bit_depth == 0:
            object.__setattr__(self, "effective_bit_depth", self.channel_bits)
        if not 1 <= self.effective_bit_depth <= self.channel_bits:
            raise RecordingError(
                f"{where}: effective bit depth {self.effective_bit_depth} must be 1..{self.channel_bits} "
                f"(the stored bits per value at {self.bit_depth} bit {self.color})")

    @property
    def channels(self) -> int:
        """Values per pixel in the file: 3 for Color, 1 otherwise."""
        return 3 if self.color == "Color" else 1

    @property
    def channel_bits(self) -> int:
        """Stored bits per value (per channel for Color)."""
        return self.bit_depth // self.channels

    @property
    def frame_bytes(self) -> int:
        """Bytes one frame takes in a `.mraw`."""
        bits = self.width * self.height * self.bit_depth
        if bits % 8:
            raise RecordingError(
                f"{self.source or 'header'}: {self.width}x{self.height} at {self.bit_depth} bit is not a whole "
                "number of bytes per frame")
        return bits // 8

    @property
    def is_sequence(self) -> bool:
        """True for an image-sequence export (TIFF/PNG/BMP/JPEG files instead of one .mraw)."""
        return self.file_format.lower() in SEQUENCE_FORMATS

    def frame_number(self, index: int) -> int:
        """Camera frame number of export index `index` (0-based)."""
        return self.start_frame + index

    def time_s(self, index: int) -> float:
        """Time of export index `index` relative to the trigger, in seconds."""
        return (self.frame_number(index) - self.trigger_frame) / self.fps if self.fps else float("nan")

    def summary(self) -> dict[str, Any]:
        """The fields that matter, JSON-ready (used by `labkit inspect --json` and stored with a recording)."""
        return {
            "source": self.source, "width": self.width, "height": self.height, "frames": self.frames,
            "bit_depth": self.bit_depth, "channel_bits": self.channel_bits, "color": self.color,
            "effective_bit_depth": self.effective_bit_depth, "effective_bit_side": self.effective_bit_side,
            "fps": self.fps, "shutter_s": self.shutter_s, "start_frame": self.start_frame,
            "trigger_frame": self.trigger_frame, "trigger_mode": self.trigger_mode,
            "file_format": self.file_format, "camera": self.camera, "date": self.date, "time": self.time,
        }


class Recording(abc.ABC):
    """One recording: a header and lazily decoded frames. Readers subclass it; use `open()`.

    Attributes
    ----------
    header : RecordingHeader
        Size, frames, bit depth, colour type, frame rate, trigger of the frames.
    header_path : Path
        What the recording was opened from: a Photron header, an image folder, a TIFF stack. A
        session stores this path (relative to itself) to open the recording again.
    mm_per_px : float or None
        Pixel scale the recording carries (an image folder's sidecar, a TIFF stack's ImageJ
        calibration); None where the format has none (Photron exports).
    cfa : str or None
        CFA phase ("RGGB", ...) where the frames are a colour sensor's Bayer plane demosaiced on
        read; None otherwise. A Photron "Raw" export of a monochrome sensor is plain mono.
    """

    #: the registry name of the reader that made it ("photron", "image-folder", "tiff-stack")
    format: str = ""
    mm_per_px: float | None = None

    def __init__(self, header: RecordingHeader, header_path: Path, cfa: str | None = None):
        self.header = header
        self.header_path = Path(header_path)
        if cfa is not None:
            cfa = cfa.upper()
            if cfa not in CFA_CODES:
                raise RecordingError(f"CFA phase {cfa!r} is not one of {sorted(CFA_CODES)}")
            if header.color not in ("Raw", "Bayer"):
                raise RecordingError(
                    f"{header_path}: a CFA phase was given but the recording's colour type is {header.color!r}; "
                    "only Raw/Bayer recordings are demosaiced")
        self.cfa = cfa

    # -- what it is ---------------------------------------------------------
    def __len__(self) -> int:
        return self.header.frames

    @property
    def fps(self) -> float:
        """Frames per second."""
        return self.header.fps

    @property
    def frame_shape(self) -> tuple[int, ...]:
        """(H, W) for mono frames, (H, W, 3) for colour ones (interleaved RGB or demosaiced)."""
        h = self.header
        return (h.height, h.width, 3) if (h.color == "Color" or self.cfa) else (h.height, h.width)

    @property
    def is_colour(self) -> bool:
        """True when frames are (H, W, 3) colour: what calibration (crosstalk) goes by."""
        return len(self.frame_shape) == 3

    @property
    @abc.abstractmethod
    def files(self) -> list[Path]:
        """Every file that makes up the recording (header first); a session checksums them."""

    @property
    def provenance(self) -> dict[str, Any]:
        """Where the frames come from, as the files say it (never guessed): format, path, camera."""
        return {"format": self.format, "path": str(self.header_path), "camera": self.header.camera,
                "files": [p.name for p in self.files]}

    def __repr__(self) -> str:
        h = self.header
        return (f"<{type(self).__name__} {self.header_path.name}: {h.frames} x {h.width}x{h.height} {h.color} "
                f"{h.bit_depth}-bit @ {h.fps:g} fps>")

    # -- access -------------------------------------------------------------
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

    def close(self) -> None:
        """Release what the reader holds (most hold nothing between reads)."""


# ---------------------------------------------------------------- the registry

@dataclasses.dataclass(frozen=True)
class Reader:
    """One recording format.

    Attributes
    ----------
    name : str
        Registry name, stored with each recording a session registers ("photron", ...).
    description : str
        What it opens, for messages ("a Photron export (.cih/.cihx + .mraw, or an image sequence)").
    claims : callable(Path) -> bool
        Whether a path is of this format: cheap (suffix, folder listing), never decodes frames.
    open : callable(Path, **options) -> Recording
        Opens a claimed path; raises RecordingError (or a subclass) naming what is wrong.
    find : callable(Path) -> list[Path]
        The recordings of this format inside a camera's export folder, sorted (each path is one
        that `open` takes); complete or not: the caller opens them to see.
    options : frozenset of str
        Keyword options `open` takes (e.g. "fps", "mm_per_px", "cfa"); others are refused.
    store_settings : callable(Path, fps, mm_per_px) -> Path, optional
        For formats without a frame rate or scale of their own: writes them beside the recording
        (a file that then belongs to it) and returns that file.
    """

    name: str
    description: str
    claims: Callable[[Path], bool]
    open: Callable[..., Recording]
    find: Callable[[Path], list[Path]]
    options: frozenset = frozenset()
    store_settings: Callable[..., Path] | None = None


#: labkit's own readers, imported (and so registered) the first time the registry is used
BUILTIN_READERS = ("labkit.io.photron", "labkit.io.images", "labkit.io.tiffstack")
ENTRY_POINT_GROUP = "labkit.readers"
_READERS: dict[str, Reader] = {}
_loaded = False


def register(reader: Reader) -> Reader:
    """Add a reader to the registry (a reader of the same name is replaced); returns it."""
    _READERS[reader.name] = reader
    return reader


def readers() -> dict[str, Reader]:
    """Every registered reader by name (labkit's own and those of installed packages)."""
    global _loaded
    if not _loaded:
        _loaded = True
        for mod in BUILTIN_READERS:
            importlib.import_module(mod)
        from importlib.metadata import entry_points

        for ep in entry_points(group=ENTRY_POINT_GROUP):
            try:
                ep.load()
            except Exception as exc:  # another package's broken plugin must not stop labkit
                import warnings

                warnings.warn(f"recording reader {ep.name!r} ({ep.value}) failed to load: {exc}", stacklevel=2)
    return dict(_READERS)


def reader_for(path: str | Path) -> Reader:
    """The one reader that claims `path`; RecordingError when none or several do."""
    p = Path(path)
    all_readers = readers()
    claiming = [r for r in all_readers.values() if _claims(r, p)]
    if len(claiming) == 1:
        return claiming[0]
    if not claiming:
        if not p.exists():
            raise RecordingError(f"{p}: not found")
        known = "; ".join(r.description for _, r in sorted(all_readers.items()))
        raise RecordingError(f"{p}: not a recording labkit reads (it reads {known})")
    names = ", ".join(r.name for r in claiming)
    raise RecordingError(f"{p}: claimed by several recording readers ({names}); open it with one of them")


def _claims(reader: Reader, p: Path) -> bool:
    try:
        return bool(reader.claims(p))
    except OSError:  # an unreadable folder: not claimed; open() names the reason
        return False


def open(path: str | Path, **options) -> Recording:  # noqa: A001 - mirrors io.open
    """Open any recording labkit reads, lazily; see the module docstring.

    Options a reader takes (`fps`, `mm_per_px`, `cfa`, `prefix`, `bits`, ...) are passed on;
    None means "the recording's own". An option the format does not take is refused by name.
    """
    p = Path(path)
    reader = reader_for(p)
    given = {k: v for k, v in options.items() if v is not None}
    extra = sorted(set(given) - set(reader.options))
    if extra:
        raise RecordingError(f"{p}: option(s) {', '.join(extra)} do not apply to {reader.description}")
    rec = reader.open(p, **given)
    if not rec.format:
        rec.format = reader.name
    return rec


def find(folder: str | Path) -> list[Path]:
    """Every recording inside a camera's export folder, of every registered format, sorted by
    name (each path one that `open` takes)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise RecordingError(f"{folder}: export folder not found")
    found: list[Path] = []
    for r in readers().values():
        found.extend(r.find(folder))
    return sorted(set(found), key=lambda q: (q.name, str(q)))


def store_settings(path: str | Path, fps: float | None = None, mm_per_px: float | None = None) -> Path:
    """Write a frame rate and pixel scale beside a recording whose format has none of its own."""
    p = Path(path)
    reader = reader_for(p)
    if reader.store_settings is None:
        raise RecordingError(f"{p}: {reader.description} carries its own frame rate; nothing to store")
    return reader.store_settings(p, fps, mm_per_px)


def check_positive(name: str, value, where) -> float:
    """`value` as a finite positive float, or RecordingError naming `name` and `where`."""
    if value is None or isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value)
                                                       and value > 0):
        raise RecordingError(f"{where}: {name} must be a positive number, got {value!r}")
    return float(value)


#: the largest settings sidecar read (a real one is ~100 bytes)
MAX_SETTINGS_BYTES = 64 * 2**10


def read_settings(p: Path, what: str, error=RecordingError) -> dict:
    """A recording's settings sidecar (JSON object: fps, mm_per_px, ...); {} when there is none.

    Read as a regular file of at most MAX_SETTINGS_BYTES (a FIFO, device or huge file is refused
    by name, as is anything that is not a JSON object)."""
    from ..paths import read_regular_file

    p = Path(p)
    if not p.exists() and not p.is_symlink():
        return {}
    raw = read_regular_file(p, MAX_SETTINGS_BYTES, what, error)
    try:
        d = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise error(f"{p}: not readable JSON ({exc})") from None
    if not isinstance(d, dict):
        raise error(f"{p}: expected a JSON object with fps, mm_per_px")
    return d


def write_settings(target: Path, settings: dict, error=RecordingError) -> Path:
    """Write a settings sidecar atomically (temporary file, fsync, rename); returns `target`."""
    target = Path(target)
    tmp = target.with_name(f".{target.name}.part")
    try:
        with builtins.open(tmp, "w") as f:  # this module's open() reads recordings
            json.dump(settings, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except OSError as exc:
        raise error(f"{target}: cannot write the recording's settings ({exc})") from None
    return target

