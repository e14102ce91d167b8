"""Photron header files: parse and write `.cih` (Key : Value text) and `.cihx` (XML).

The header of a Photron FASTCAM export describes the frames in its `.mraw` (or image sequence):
size, bit depth, colour type, frame rate, shutter and trigger position. Both forms map onto one
typed `RecordingHeader` (labkit.io.recording; `PhotronHeader` is the same class).

Facts this rests on (checked on real exports, see tests/data/photron/README.md):
- `.cih` text may be Shift-JIS (cp932); we decode utf-8-sig and fall back to cp932.
- `.cihx` starts with a binary preamble and may end with a binary trailer; the XML is the bytes from
  `<cih>` to `</cih>`.
- `shutterSpeed` is a denominator (50000 means 1/50000 s); `shutterSpeedNsec` gives it in ns.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

from ..errors import PhotronFormatError, RecordingError
from ..paths import printable, read_regular_file
from .recording import (COLOR_BITS, COLOR_TYPES, MAX_FRAMES, MAX_SIDE_PX, MONO_BITS,  # noqa: F401
                        SEQUENCE_FORMATS, RecordingHeader)

#: Largest header file read (real ones are 1-20 KiB); a larger "header" is refused unread.
MAX_HEADER_BYTES = 4 * 2**20
#: Deepest XML nesting accepted in a `.cihx` (real ones nest 4 levels).
MAX_XML_DEPTH = 32


#: the header type of every recording; a Photron header is one (the name is kept for readers of it)
PhotronHeader = RecordingHeader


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
    if suffix not in (".cih", ".cihx"):
        raise PhotronFormatError(f"{path}: not a Photron header (expected .cih or .cihx)")
    try:
        return parse_cihx(path, raw) if suffix == ".cihx" else parse_cih(path, raw)
    except RecordingError as exc:  # the header's fields, as RecordingHeader checks them
        if isinstance(exc, PhotronFormatError):
            raise
        raise PhotronFormatError(str(exc)) from None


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
