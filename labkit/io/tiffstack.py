"""Multi-page TIFF stacks as recordings: the format ImageJ/Fiji and most camera software export.

    rec = tiffstack.open("drop_07.tif", fps=20538)   # or labkit.io.recording.open(...)
    len(rec), rec.fps, rec.mm_per_px                 # pages, frames/s, mm per pixel (or None)
    frame = rec[0]                                   # (H, W) or (H, W, 3) uint16 counts

Every page is one frame: mono (H, W) or RGB (H, W, 3), 8- or 16-bit unsigned, uncompressed or
compressed as libtiff/tifffile read it; all pages share one shape (a stack whose pages differ
is refused). Frames are read through tifffile, page by page, on access.

Frame rate and pixel scale come, in this order, from the options given, from a sidecar
`NAME.tif.labkit.json` beside the stack (written by `store_settings`, e.g. through `labkit
session ingest --fps`), and from ImageJ's calibration in the file (`finterval` in seconds; an
X resolution in pixels per `unit` where `unit` is a length: mm, micron/um/µm, nm, cm). A TIFF's
plain resolution tags (dots per inch, 72 by default) are not a scale and are ignored. A stack
without a frame rate is refused with what to give.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import RecordingError
from . import imagefile, recording
from .recording import Recording, RecordingHeader

SUFFIXES = (".tif", ".tiff")
SIDECAR_SUFFIX = ".labkit.json"
#: ImageJ length units -> mm
UNITS_MM = {"mm": 1.0, "millimeter": 1.0, "micron": 1e-3, "um": 1e-3, "\u00b5m": 1e-3, "\u03bcm": 1e-3,
            "nm": 1e-6, "cm": 10.0, "m": 1e3}


class TiffStackError(RecordingError):
    """A TIFF stack cannot be read as a recording (pages differ, no frame rate, truncated, ...)."""


def sidecar_path(path: Path) -> Path:
    return path.with_name(path.name + SIDECAR_SUFFIX)


def _read_sidecar(path: Path) -> dict:
    return recording.read_settings(sidecar_path(path), "TIFF-stack settings file", TiffStackError)


def _imagej_calibration(tif) -> tuple[float | None, float | None]:
    """(fps, mm_per_px) from ImageJ's metadata; None where it does not say."""
    meta = tif.imagej_metadata or {}
    fps = None
    finterval = meta.get("finterval")
    if isinstance(finterval, (int, float)) and finterval > 0 and np.isfinite(finterval):
        fps = 1.0 / float(finterval)
    mm = None
    unit = str(meta.get("unit", "")).strip().lower().replace("\\u00b5", "\u00b5")
    if unit in UNITS_MM:
        tag = tif.pages[0].tags.get("XResolution")
        if tag is not None:
            num, den = tag.value
            if num > 0 and den > 0:
                mm = den / num * UNITS_MM[unit]
    return fps, mm


class TiffStackRecording(Recording):
    """One multi-page TIFF; see the module docstring. Use `open()`."""

    format = "tiff-stack"

    def __init__(self, path: Path, header: RecordingHeader, page_shape: tuple[int, ...], mm_per_px: float | None,
                 sidecar: Path | None):
        super().__init__(header, path)
        self._page_shape = page_shape
        self.mm_per_px = mm_per_px
        self._sidecar = sidecar

    @property
    def files(self) -> list[Path]:
        return [self.header_path] + ([self._sidecar] if self._sidecar else [])

    def _read(self, a: int, b: int, out: np.ndarray | None = None) -> np.ndarray:
        h = self.header
        if b <= a:
            return np.empty((0,) + self.frame_shape, np.uint16)
        block = _pages(self.header_path, a, b, self._page_shape)
        if block.shape[1:] != self.frame_shape:
            raise TiffStackError(f"{self.header_path}: frames {a}..{b - 1} are {block.shape[1:]}, the stack "
                                 f"{self.frame_shape}")
        for k in range(b - a):
            imagefile.check_bits(block[k], h.effective_bit_depth, h.effective_bit_side,
                                 f"{self.header_path}: frame {a + k}", TiffStackError)
        res = out if (out is not None and out.shape == block.shape) else np.empty(block.shape, np.uint16)
        res[...] = block
        return res


def _pages(path: Path, a: int, b: int, frame: tuple[int, ...]) -> np.ndarray:
    """Pages a..b-1 as a (b-a, H, W[, 3]) array of the file's dtype; `frame` is one page's shape in
    the file ((H, W), or (H, W, 3|4): alpha is dropped)."""
    import tifffile

    try:
        with tifffile.TiffFile(path) as tif:
            block = np.asarray(tif.asarray(key=slice(a, b), series=0))
        block = block.reshape((b - a,) + tuple(frame))
    except Exception as exc:  # tifffile and its codecs raise many kinds for a broken file
        raise TiffStackError(f"{path}: frames {a}..{b - 1} cannot be read ({' '.join(str(exc).split())})") from None
    return block[..., :3] if block.ndim == 4 else block


def open(path: str | Path, fps: float | None = None, mm_per_px: float | None = None,  # noqa: A001
         bits: int | None = None) -> TiffStackRecording:
    """Open a multi-page TIFF as a recording (see the module docstring).

    `bits`: significant bits per sample (default: 8 for 8-bit stacks, estimated for 16-bit ones).
    """
    import tifffile

    p = Path(path)
    try:
        if not p.is_file():
            raise TiffStackError(f"{p}: not found" if not p.exists() else f"{p}: is not a regular file")
        size = os.stat(p).st_size
    except OSError as exc:
        raise TiffStackError(f"{p}: cannot read ({exc.strerror})") from None
    try:
        with tifffile.TiffFile(p) as tif:
            series = tif.series
            if not series:
                raise TiffStackError(f"{p}: holds no image pages")
            if len(series) > 1:
                shapes = ", ".join(str(s.shape) for s in series[:4])
                raise TiffStackError(f"{p}: pages of different shapes ({shapes}{', ...' if len(series) > 4 else ''}); "
                                     "a stack's frames must share one size and depth")
            s = series[0]
            shape, dtype, axes = tuple(s.shape), np.dtype(s.dtype), s.axes
            ij_fps, ij_mm = _imagej_calibration(tif)
            last = tif.pages[len(tif.pages) - 1] if len(tif.pages) else None
            ends = ([int(o) + int(c) for o, c in zip(last.dataoffsets, last.databytecounts)]
                    if last is not None and hasattr(last, "dataoffsets") else [])
            if s.dataoffset is not None:
                ends.append(int(s.dataoffset) + int(s.nbytes))
    except TiffStackError:
        raise
    except Exception as exc:
        raise TiffStackError(f"{p}: not a readable TIFF ({' '.join(str(exc).split())})") from None
    if ends and max(ends) > size:
        raise TiffStackError(f"{p}: TIFF stack is truncated ({size} bytes; its last frame reaches byte {max(ends)})")
    if "S" in axes[:-1]:
        raise TiffStackError(f"{p}: colour samples stored as separate planes (axes {axes}, shape {shape}); labkit "
                             "reads interleaved RGB (planar configuration 1) or mono stacks")
    colour = axes.endswith("S") and shape[-1] in (3, 4)
    frame_dims = 3 if colour else 2
    n = int(np.prod(shape[:-frame_dims])) if len(shape) > frame_dims else 1
    if len(shape) - frame_dims > 1 and sorted(shape[:-frame_dims])[-2] > 1:
        raise TiffStackError(f"{p}: a {len(shape)}-dimensional stack (axes {axes}, shape {shape}); labkit reads "
                             "one time series of 2D frames: export one channel and one slice")
    height, width = shape[-frame_dims], shape[-frame_dims + 1]
    if dtype not in (np.uint8, np.uint16):
        raise TiffStackError(f"{p}: {dtype} samples; expected 8- or 16-bit unsigned integers")
    if width * height > imagefile.MAX_FRAME_PIXELS:
        raise TiffStackError(f"{p}: {width}x{height} px frames; frames up to "
                             f"{imagefile.MAX_FRAME_PIXELS / 1e6:.0f} MP are read")
    side = _read_sidecar(p)
    fps = fps if fps is not None else side.get("fps", ij_fps)
    mm_per_px = mm_per_px if mm_per_px is not None else side.get("mm_per_px", ij_mm)
    if fps is None:
        raise TiffStackError(f"{p}: the stack has no frame rate (no ImageJ frame interval); give it (--fps) "
                             f"or store it with 'labkit session ingest ... --fps'")
    fps = recording.check_positive("fps", fps, p)
    if mm_per_px is not None:
        mm_per_px = recording.check_positive("mm_per_px", mm_per_px, p)
    stored = dtype.itemsize * 8
    picks = sorted({0, n // 2, n - 1})
    page_shape = tuple(int(v) for v in shape[-frame_dims:])
    probe = [_pages(p, i, i + 1, page_shape)[0] for i in picks]
    if bits is None:
        eff, side_bits = imagefile.significant_bits(probe, stored)
    else:
        if isinstance(bits, bool) or not 1 <= int(bits) <= stored:
            raise TiffStackError(f"{p}: bits={bits} does not fit the {stored}-bit stack")
        eff, side_bits = int(bits), "Lower"
    header = RecordingHeader(width=int(width), height=int(height), frames=n, bit_depth=stored * (3 if colour else 1),
                             color="Color" if colour else "Mono", effective_bit_depth=eff,
                             effective_bit_side=side_bits, fps=float(fps), file_format="TiffStack",
                             camera="TIFF stack", source=str(p), extra={"mm_per_px": mm_per_px, "axes": axes})
    sc = sidecar_path(p)
    return TiffStackRecording(p, header, page_shape, mm_per_px, sc if sc.exists() else None)


def store_settings(path: str | Path, fps: float | None = None, mm_per_px: float | None = None) -> Path:
    """Write a stack's frame rate and pixel scale to its sidecar (atomically); returns the sidecar."""
    p = Path(path)
    side = _read_sidecar(p)
    fps = fps if fps is not None else side.get("fps")
    mm = mm_per_px if mm_per_px is not None else side.get("mm_per_px")
    rec = open(p, fps, mm)  # refuse before writing anything (and take ImageJ's values where none given)
    return recording.write_settings(sidecar_path(p), {"fps": rec.fps, "mm_per_px": rec.mm_per_px}, TiffStackError)


def _claims(p: Path) -> bool:
    return p.suffix.lower() in SUFFIXES and not p.is_dir()


def _is_stack(p: Path) -> bool:
    """More than one page (a single-page TIFF in an export folder is a frame of something else)."""
    import tifffile

    try:
        with tifffile.TiffFile(p) as tif:
            return len(tif.series) == 1 and len(tif.series[0].shape) >= 3 and not (
                tif.series[0].axes.endswith("S") and len(tif.series[0].shape) == 3)
    except Exception:
        return False


def _find(folder: Path) -> list[Path]:
    """The TIFF stacks directly inside an export folder (multi-page files only)."""
    return sorted(q for q in folder.iterdir()
                  if q.suffix.lower() in SUFFIXES and q.is_file() and not q.name.startswith(".") and _is_stack(q))


READER = recording.register(recording.Reader(
    name="tiff-stack", description="multi-page TIFF stacks (.tif/.tiff, e.g. from ImageJ/Fiji)",
    claims=_claims, open=open, find=_find, options=frozenset({"fps", "mm_per_px", "bits"}),
    store_settings=store_settings))
