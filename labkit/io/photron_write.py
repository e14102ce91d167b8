"""Write Photron exports: `.cihx`/`.cih` + `.mraw` (mono 8/10/12/16, Color 24/36/48, Raw/Bayer)
and image-sequence exports (TIFF/PNG/BMP + `.cih`).

Used by the simulated camera and the tests. Writes are atomic per export: frames go to
`NAME.mraw.part`, which is renamed when complete, and the header is written last (also via a
temporary name), so a folder watcher never sees a header whose frames are incomplete.
"""

from __future__ import annotations

import datetime as _dt
import os
from pathlib import Path
from typing import Iterable

import numpy as np

from ..errors import PhotronFormatError
from ..fileutil import atomic_path, atomic_write_bytes
from . import mraw_codec
from .cih import PhotronHeader, header_to_cih, header_to_cihx




def _stem(path: str | Path) -> Path:
    path = Path(path)
    return path.with_suffix("") if path.suffix.lower() in (".cih", ".cihx", ".mraw") else path


class MrawWriter:
    """Stream frames into a new `.mraw` export; the header is written on `close()`.

    Parameters
    ----------
    path : str or Path
        Export name: `NAME`, `NAME.cihx`, `NAME.cih` or `NAME.mraw`.
    width, height : int
        Frame size in pixels.
    bit_depth : int
        Stored bits per value: 8/10/12/16 for Mono/Raw/Bayer, 24/36/48 for Color.
    color : {"Mono", "Color", "Raw", "Bayer"}
    fps : float
        Recording rate, frames per second.
    shutter_s : float, optional
        Exposure in seconds (default: one frame period).
    start_frame, trigger_frame : int
        Camera frame numbers of the first frame and of the trigger.
    header : {"cihx", "cih"}
        Header format to write.
    camera : str
        Camera model written into the header.
    effective_bit_depth : int, optional
        Significant bits per channel (default: the stored bits per channel).
    overwrite : bool
        Replace an existing export of the same name (refused by default).

    Use as a context manager; an exception inside the block removes the partial file.
    """

    def __init__(self, path, width: int, height: int, *, bit_depth: int = 12, color: str = "Mono",
                 fps: float = 7500.0, shutter_s: float | None = None, start_frame: int = 0,
                 trigger_frame: int = 0, header: str = "cihx", camera: str = "labkit photron writer",
                 effective_bit_depth: int | None = None, overwrite: bool = False):
        if header not in ("cihx", "cih"):
            raise PhotronFormatError(f"header format {header!r} is not 'cihx' or 'cih'")
        self.stem = _stem(path)
        self.header_kind = header
        now = _dt.datetime.now()
        # Validate the description up front (PhotronHeader checks colour type and bit depth).
        self._template = PhotronHeader(
            width=width, height=height, frames=0, bit_depth=bit_depth, color=color,
            effective_bit_depth=effective_bit_depth or 0, fps=float(fps),
            shutter_s=float(shutter_s if shutter_s is not None else 1.0 / fps),
            start_frame=start_frame, trigger_frame=trigger_frame, trigger_mode="Start",
            file_format="Mraw", camera=camera, date=now.strftime("%Y/%m/%d"), time=now.strftime("%H:%M:%S"),
            source=str(self.stem) + "." + header)
        self._template.frame_bytes  # noqa: B018 - raises if a frame is not a whole number of bytes
        self.frames = 0
        self.mraw_path = self.stem.with_suffix(".mraw")
        if not overwrite:
            for existing in (self.mraw_path, self.stem.with_suffix(".cihx"), self.stem.with_suffix(".cih")):
                if existing.exists():
                    raise PhotronFormatError(f"{existing}: an export of that name exists; refusing to overwrite "
                                             "recorded data (pass overwrite=True to replace it)")
        self._part = self.mraw_path.with_name(self.mraw_path.name + ".part")
        self.stem.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self._part.open("wb")

    def append(self, frames: np.ndarray) -> None:
        """Append one frame (H, W[, 3]) or a block (k, H, W[, 3]) of uint values."""
        t = self._template
        shape = (t.height, t.width, 3) if t.channels == 3 else (t.height, t.width)
        arr = np.asarray(frames)
        if arr.shape == shape:
            arr = arr[None]
        if arr.shape[1:] != shape:
            raise PhotronFormatError(f"{self.mraw_path}: frame shape {arr.shape[1:]} does not match {shape}")
        if arr.dtype.kind not in "ui":
            raise PhotronFormatError(f"{self.mraw_path}: frames must be integer counts, got {arr.dtype}")
        self._fh.write(mraw_codec.pack(arr, t.channel_bits).tobytes())
        self.frames += arr.shape[0]

    def close(self) -> PhotronHeader:
        """Finish the export: rename the frames file, then write the header. Returns the header."""
        import dataclasses

        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        os.replace(self._part, self.mraw_path)
        header = dataclasses.replace(self._template, frames=self.frames)
        hpath = self.stem.with_suffix("." + self.header_kind)
        data = header_to_cihx(header) if self.header_kind == "cihx" else header_to_cih(header).encode("utf-8")
        atomic_write_bytes(hpath, data)
        return header

    def abort(self) -> None:
        """Discard the partial export."""
        self._fh.close()
        self._part.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False


def write(path, frames: np.ndarray | Iterable[np.ndarray], *, fps: float, bit_depth: int | None = None,
          color: str | None = None, **kwargs) -> Path:
    """Write a whole export at once and return the header path.

    `frames` is a (N, H, W) or (N, H, W, 3) integer array (or an iterable of frames). Without
    `color`, a 3-channel array is written as "Color", a 2-D one as "Mono"; without `bit_depth`,
    12 bit per channel. Other keyword arguments go to `MrawWriter`.
    """
    first = None
    it = iter(frames) if not isinstance(frames, np.ndarray) else None
    if it is not None:
        first = np.asarray(next(it))
        shape = first.shape
    else:
        shape = frames.shape[1:]
    rgb = len(shape) == 3
    color = color or ("Color" if rgb else "Mono")
    bit_depth = bit_depth or (36 if color == "Color" else 12)
    w = MrawWriter(path, shape[1], shape[0], bit_depth=bit_depth, color=color, fps=fps, **kwargs)
    with w:
        if it is None:
            for k in range(0, len(frames), 64):
                w.append(frames[k:k + 64])
        else:
            w.append(first)
            for f in it:
                w.append(np.asarray(f))
    return w.stem.with_suffix("." + w.header_kind)


def write_sequence(path, frames: np.ndarray, *, fps: float, fmt: str = "tiff", bit_depth: int = 16,
                   start_frame: int = 0, trigger_frame: int = 0, shutter_s: float | None = None,
                   camera: str = "labkit photron writer") -> Path:
    """Write an image-sequence export: `NAME000001.tif` ... plus `NAME.cih`. Returns the header path.

    `frames` is (N, H, W) or (N, H, W, 3) RGB; `bit_depth` is 8 or 16 per channel (PNG/TIFF hold
    16-bit, BMP only 8-bit).
    """
    import cv2  # here, not at module import: readers of .mraw exports never need it

    fmt = fmt.lower()
    ext = {"tiff": ".tif", "tif": ".tif", "png": ".png", "bmp": ".bmp"}.get(fmt)
    if ext is None:
        raise PhotronFormatError(f"sequence format {fmt!r} is not tiff, png or bmp")
    if fmt == "bmp" and bit_depth != 8:
        raise PhotronFormatError("BMP sequences hold 8-bit values only")
    stem = _stem(path)
    stem.parent.mkdir(parents=True, exist_ok=True)
    frames = np.asarray(frames)
    rgb = frames.ndim == 4
    dtype = np.uint8 if bit_depth == 8 else np.uint16
    for i, f in enumerate(frames):
        img = f.astype(dtype)
        if rgb:
            img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        target = stem.with_name(f"{stem.name}{i + 1:06d}{ext}")
        with atomic_path(target) as tmp:
            if not cv2.imwrite(str(tmp), img):
                raise PhotronFormatError(f"{target}: OpenCV could not write this image")
    now = _dt.datetime.now()
    header = PhotronHeader(
        width=frames.shape[2], height=frames.shape[1], frames=len(frames),
        bit_depth=bit_depth * (3 if rgb else 1), color="Color" if rgb else "Mono", fps=float(fps),
        shutter_s=float(shutter_s if shutter_s is not None else 1.0 / fps), start_frame=start_frame,
        trigger_frame=trigger_frame, file_format={"tif": "Tiff", "tiff": "Tiff"}.get(fmt, fmt.capitalize()),
        camera=camera, date=now.strftime("%Y/%m/%d"), time=now.strftime("%H:%M:%S"))
    hpath = stem.with_suffix(".cih")
    atomic_write_bytes(hpath, header_to_cih(header).encode("utf-8"))
    return hpath
