"""Photron header files: parse and write `.cih` (Key : Value text) and `.cihx` (XML).

The header of a Photron FASTCAM export describes the frames in its `.mraw` (or image sequence):
size, bit depth, colour type, frame rate, shutter and trigger position. Both forms map onto one
typed `PhotronHeader`.

Facts this rests on (checked on real exports, see tests/data/photron/README.md):
- `.cih` text may be Shift-JIS (cp932); we decode utf-8-sig and fall back to cp932.
- `.cihx` starts with a binary preamble and may end with a binary trailer; the XML is the bytes from
  `<cih>` to `</cih>`.
- `shutterSpeed` is a denominator (50000 means 1/50000 s); `shutterSpeedNsec` gives it in ns.
"""

from __future__ import annotations

import dataclasses
import math
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

from ..errors import PhotronFormatError
from ..paths import printable, read_regular_file

#: Colour types as Photron writes them in `colorInfo/type` / "Color Type".
COLOR_TYPES = ("Mono", "Color", "Raw", "Bayer")
#: Bits per stored pixel value that labkit can decode, per colour type.
MONO_BITS = (8, 10, 12, 16)
COLOR_BITS = (24, 36, 48)  # interleaved RGB: 8/12/16 bit per channel
SEQUENCE_FORMATS = ("tiff", "tif", "png", "bmp", "jpg", "jpeg")
#: Largest header file read (real ones are 1-20 KiB); a larger "header" is refused unread.
MAX_HEADER_BYTES = 4 * 2**20
#: Deepest XML nesting accepted in a `.cihx` (real ones nest 4 levels).
MAX_XML_DEPTH = 32
#: Bounds of the integer fields: no camera has a side over 2**16 px or more than 2**31 frames.
MAX_SIDE_PX = 2**16
MAX_FRAMES = 2**31


@dataclasses.dataclass(frozen=True)
class PhotronHeader:
    """What a Photron header says about its frames.

    Attributes
    ----------
    width, height : int
        Frame size in pixels.
    frames : int
        Number of frames in the export (`totalFrame`).
    bit_depth : int
        Bits per stored pixel: 8/10/12/16 for Mono/Raw/Bayer, 24/36/48 for Color (all channels).
    color : str
        One of "Mono", "Color" (interleaved RGB), "Raw" or "Bayer" (one CFA plane).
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
        "Mraw" or an image-sequence format ("Tiff", "Png", "Bmp", "Jpeg").
    camera : str
        Camera model (`deviceName` / "Camera Type").
    date, time : str
        Recording date and time as written in the header.
    source : str
        Path of the header file it was read from ("" when built in memory).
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
            raise PhotronFormatError(f"{where}: colour type {self.color!r} is not one of {COLOR_TYPES}")
        allowed = COLOR_BITS if self.color == "Color" else MONO_BITS
        if self.bit_depth not in allowed:
            raise PhotronFormatError(
                f"{where}: bit depth {self.bit_depth} is not supported for colour type {self.color!r} "
                f"(expected one of {allowed})")
        for name in ("width", "height"):
            if getattr(self, name) <= 0:
                raise PhotronFormatError(f"{where}: {name} must be positive, got {getattr(self, name)}")
        if self.frames < 0:
            raise PhotronFormatError(f"{where}: frames must be >= 0, got {self.frames}")
        for name, top in (("width", MAX_SIDE_PX), ("height", MAX_SIDE_PX), ("frames", MAX_FRAMES)):
            if getattr(self, name) > top:
                raise PhotronFormatError(f"{where}: {name} {getattr(self, name)} is larger than {top}")
        for name in ("start_frame", "trigger_frame"):
            if abs(getattr(self, name)) > MAX_FRAMES:
                raise PhotronFormatError(f"{where}: {name} {getattr(self, name)} is outside +-{MAX_FRAMES}")
        for name, unit in (("fps", "frames/s"), ("shutter_s", "s")):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise PhotronFormatError(f"{where}: {name} must be a finite number >= 0 {unit}, got {value}")
        if self.effective_bit_depth == 0:
            object.__setattr__(self, "effective_bit_depth", self.channel_bits)
        if not 1 <= self.effective_bit_depth <= self.channel_bits:
            raise PhotronFormatError(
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
            raise PhotronFormatError(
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
        """The fields that matter, JSON-ready (used by `labkit inspect --json`)."""
        return {
            "source": self.source, "width": self.width, "height": self.height, "frames": self.frames,
            "bit_depth": self.bit_depth, "channel_bits": self.channel_bits, "color": self.color,
            "effective_bit_depth": self.effective_bit_depth, "effective_bit_side": self.effective_bit_side,
            "fps": self.fps, "shutter_s": self.shutter_s, "start_frame": self.start_frame,
            "trigger_frame": self.trigger_frame, "trigger_mode": self.trigger_mode,
            "file_format": self.file_format, "camera": self.camera, "date": self.date, "time": self.time,
        }


# ---------------------------------------------------------------- parsing

def _decode_text(raw: bytes, path: Path) -> str:
    for enc in ("utf-8-sig", "cp932"):
        try:
            return raw.decode(enc)
        except UnicodeDecodeError:
            continue
    raise PhotronFormatError(f"{path}: header is neither UTF-8 nor Shift-JIS (cp932) text")


def _flatten(root: ET.Element, path: Path) -> dict[str, str]:
    """Leaves of the XML tree as {"a/b/c": text}; iterative, and refusing absurd nesting."""
    out: dict[str, str] = {}
    stack = [(root, "", 0)]
    while stack:
        elem, prefix, depth = stack.pop()
        if depth > MAX_XML_DEPTH:
            raise PhotronFormatError(f"{path}: the <cih> XML nests deeper than {MAX_XML_DEPTH} levels; "
                                     "not a Photron header")
        children = list(elem)
        if not children:
            # Repeated leaves (e.g. externalInInfo) keep the first; they do not matter to us.
            out.setdefault(_clean(prefix), _clean((elem.text or "").strip()))
            continue
        for child in reversed(children):  # reversed: the stack pops them in document order
            tag = child.tag if isinstance(child.tag, str) else "?"  # comments/PIs have a function as tag
            stack.append((child, f"{prefix}/{tag}" if prefix else tag, depth + 1))
    return out


def _clean(text: str) -> str:
    """Header text with control characters (ESC, NUL, ...) escaped: it is printed to terminals."""
    return printable(text)


def _num(fields: dict[str, str], key: str, path: Path, cast=int, default=None, required=True):
    """Field `key` as an int (whole numbers only) or a finite float; a clear error otherwise."""
    value = fields.get(key)
    if value is None or value == "":
        if required and default is None:
            raise PhotronFormatError(f"{path}: required field {key!r} is missing")
        return default
    shown = value if len(value) <= 40 else value[:37] + "..."
    expected = "a whole number" if cast is int else "a number"
    try:
        number = float(value)
    except ValueError:
        raise PhotronFormatError(f"{path}: field {key!r} has value {shown!r}, expected {expected}") from None
    if not math.isfinite(number):
        raise PhotronFormatError(f"{path}: field {key!r} has value {shown!r}, expected a finite number")
    if cast is not int:
        return cast(number)
    if not number.is_integer():
        raise PhotronFormatError(f"{path}: field {key!r} has value {shown!r}, expected {expected}")
    return int(number)


def _shutter_from(denominator: float | None, nsec: float | None) -> float:
    if nsec:
        return float(nsec) * 1e-9
    if denominator:
        return 1.0 / float(denominator)
    return 0.0


def parse_cihx(path: Path, raw: bytes) -> PhotronHeader:
    """Parse the bytes of a `.cihx` file (binary preamble and trailer allowed)."""
    start, end = raw.find(b"<cih>"), raw.rfind(b"</cih>")
    if start < 0 or end < 0 or end < start:
        raise PhotronFormatError(f"{path}: no <cih>...</cih> block found; not a .cihx header")
    try:
        root = ET.fromstring(raw[start:end + len(b"</cih>")].decode("utf-8", errors="strict"))
    except (ET.ParseError, UnicodeDecodeError) as exc:
        raise PhotronFormatError(f"{path}: the <cih> XML cannot be parsed ({exc})") from None
    f = _flatten(root, path)
    p = path
    return PhotronHeader(
        width=_num(f, "imageDataInfo/resolution/width", p),
        height=_num(f, "imageDataInfo/resolution/height", p),
        frames=_num(f, "frameInfo/totalFrame", p),
        bit_depth=_num(f, "imageDataInfo/colorInfo/bit", p),
        color=f.get("imageDataInfo/colorInfo/type", "Mono") or "Mono",
        effective_bit_depth=_num(f, "imageDataInfo/effectiveBit/depth", p, default=0, required=False),
        effective_bit_side=f.get("imageDataInfo/effectiveBit/side", "Lower") or "Lower",
        fps=_num(f, "recordInfo/recordRate", p, cast=float),
        shutter_s=_shutter_from(_num(f, "recordInfo/shutterSpeed", p, float, 0.0, False),
                                _num(f, "recordInfo/shutterSpeedNsec", p, float, 0.0, False)),
        start_frame=_num(f, "frameInfo/startFrame", p, default=0, required=False),
        trigger_frame=_num(f, "frameInfo/correctTriggerFrame", p, default=0, required=False),
        trigger_mode=f.get("recordInfo/triggerMode/mode", f.get("recordInfo/triggerMode/pdcMode", "")),
        file_format=f.get("imageFileInfo/fileFormat", "Mraw") or "Mraw",
        camera=f.get("deviceInfo/deviceName", ""),
        date=f.get("fileInfo/date", ""),
        time=f.get("fileInfo/time", ""),
        source=str(path),
        extra=f,
    )


def parse_cih(path: Path, raw: bytes) -> PhotronHeader:
    """Parse the bytes of a text `.cih` file."""
    text = _decode_text(raw, path)
    f: dict[str, str] = {}
    for line in text.splitlines():
        if " : " not in line:
            continue
        key, _, value = line.partition(" : ")
        f.setdefault(_clean(key.strip()), _clean(value.strip()))
    if "Image Width" not in f:
        raise PhotronFormatError(f"{path}: no 'Image Width : ...' line; not a .cih header")
    shutter_text = f.get("Shutter Speed(s)", "")
    shutter = 0.0
    if shutter_text:
        try:
            shutter = (1.0 / float(shutter_text.split("/", 1)[1]) if "/" in shutter_text
                       else float(shutter_text))
            if not (math.isfinite(shutter) and shutter >= 0):
                raise ValueError(shutter)
        except (ValueError, ZeroDivisionError, OverflowError):
            raise PhotronFormatError(f"{path}: field 'Shutter Speed(s)' = {shutter_text!r} is not 1/N or seconds")\
                from None
    p = path
    return PhotronHeader(
        width=_num(f, "Image Width", p), height=_num(f, "Image Height", p),
        frames=_num(f, "Total Frame", p), bit_depth=_num(f, "Color Bit", p),
        color=f.get("Color Type", "Mono") or "Mono",
        effective_bit_depth=_num(f, "EffectiveBit Depth", p, default=0, required=False),
        effective_bit_side=f.get("EffectiveBit Side", "Lower") or "Lower",
        fps=_num(f, "Record Rate(fps)", p, cast=float), shutter_s=shutter,
        start_frame=_num(f, "Start Frame", p, default=0, required=False),
        trigger_frame=_num(f, "Correct Trigger Frame", p, default=0, required=False),
        trigger_mode=f.get("Trigger Mode", ""), file_format=f.get("File Format", "MRaw") or "MRaw",
        camera=f.get("Camera Type", ""), date=f.get("Date", ""), time=f.get("Time", ""),
        source=str(path), extra=f,
    )


def read_header(path: str | Path) -> PhotronHeader:
    """Read a `.cih` or `.cihx` file into a `PhotronHeader`."""
    path = Path(path)
    raw = read_regular_file(path, MAX_HEADER_BYTES, "header file", PhotronFormatError)
    suffix = path.suffix.lower()
    if suffix == ".cihx":
        return parse_cihx(path, raw)
    if suffix == ".cih":
        return parse_cih(path, raw)
    raise PhotronFormatError(f"{path}: not a Photron header (expected .cih or .cihx)")


# ---------------------------------------------------------------- writing

def header_to_cih(h: PhotronHeader) -> str:
    """Text `.cih` form of a header (the subset Photron Viewer and pyMRAW read)."""
    shutter = f"1/{round(1.0 / h.shutter_s)}" if h.shutter_s else "0"
    lines = [
        "#Camera Information Header",
        f"Date : {h.date}", f"Time : {h.time}", f"Camera Type : {h.camera}",
        f"Record Rate(fps) : {h.fps:g}", f"Shutter Speed(s) : {shutter}",
        f"Trigger Mode : {h.trigger_mode or 'Start'}",
        f"Total Frame : {h.frames}", f"Original Total Frame : {h.frames}",
        f"Start Frame : {h.start_frame}", f"Correct Trigger Frame : {h.trigger_frame}",
        f"Image Width : {h.width}", f"Image Height : {h.height}",
        f"Color Type : {h.color}", f"Color Bit : {h.bit_depth}",
        f"File Format : {h.file_format if h.is_sequence else 'MRaw'}",
        f"EffectiveBit Depth : {h.effective_bit_depth}", f"EffectiveBit Side : {h.effective_bit_side}",
        "Comment Text : written by labkit",
        "", "END",
    ]
    return "\r\n".join(lines) + "\r\n"


def header_to_cihx(h: PhotronHeader) -> bytes:
    """`.cihx` form of a header: a short preamble, then the XML, each tag on its own line."""
    shutter_den = round(1.0 / h.shutter_s) if h.shutter_s else 0
    shutter_ns = round(h.shutter_s * 1e9)
    xml = f"""<cih>
    <fileInfo>
        <version>1.0</version>
        <date>{h.date}</date>
        <time>{h.time}</time>
        <writer>labkit</writer>
    </fileInfo>
    <imageFileInfo>
        <digitsOfFileNumber>6</digitsOfFileNumber>
        <fileFormat>{h.file_format}</fileFormat>
        <resolution>
            <width>{h.width}</width>
            <height>{h.height}</height>
        </resolution>
    </imageFileInfo>
    <imageDataInfo>
        <resolution>
            <width>{h.width}</width>
            <height>{h.height}</height>
        </resolution>
        <colorInfo>
            <type>{h.color}</type>
            <bit>{h.bit_depth}</bit>
        </colorInfo>
        <effectiveBit>
            <depth>{h.effective_bit_depth}</depth>
            <side>{h.effective_bit_side}</side>
        </effectiveBit>
    </imageDataInfo>
    <frameInfo>
        <recordedFrame>{h.frames}</recordedFrame>
        <totalFrame>{h.frames}</totalFrame>
        <startFrame>{h.start_frame}</startFrame>
        <correctTriggerFrame>{h.trigger_frame}</correctTriggerFrame>
        <skipFrame>1</skipFrame>
    </frameInfo>
    <recordInfo>
        <recordRate>{h.fps:g}</recordRate>
        <shutterSpeed>{shutter_den}</shutterSpeed>
        <shutterSpeedNsec>{shutter_ns}</shutterSpeedNsec>
        <triggerMode>
            <mode>{h.trigger_mode or 'Start'}</mode>
        </triggerMode>
    </recordInfo>
    <deviceInfo>
        <deviceName>{h.camera}</deviceName>
    </deviceInfo>
    <basicInfo>
        <comment>written by labkit</comment>
        <cameraName>Camera_1</cameraName>
    </basicInfo>
</cih>
"""
    preamble = b"!!! This file can not be edited. !!!" + b"\x00" * 8 + b"\n"
    return preamble + xml.encode("utf-8")
