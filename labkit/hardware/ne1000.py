"""New Era NE-1000 syringe pump (second dispenser backend), basic RS-232 mode.

Commands `[addr]<CMD>[args]\r`, replies `STX <addr:2><status>[data] ETX` (9600 8N1). Status
letters, alarms (A?R reset, A?S stall, A?T safe-mode timeout, A?E, A?O) and errors (?, ?NA, ?OOR,
?COM, ?IGN) are mapped to clear messages.

Safe mode (`safe_mode=True`): packets `STX <length> <data> <CRC-16 hi> <CRC-16 lo> ETX`, length
counting the bytes after STX (itself, data, CRC, ETX), CRC-16/CCITT (XMODEM: polynomial 0x1021,
initial value 0) over the data; the manual's example `SAF0` -> CRC 0x5543 pins the variant.
`SAF<n>` arms the pump's watchdog: without a valid packet for n seconds it stops with A?T.
"""

from __future__ import annotations

import binascii
import math
import time
from dataclasses import dataclass

from ..errors import DeviceError, SafetyLimitError
from .backends import register_backend
from .errors import StopNotConfirmed
from .serial_link import SerialLink

STATUS = {"I": "infusing", "W": "withdrawing", "S": "stopped", "P": "paused", "T": "timed pause",
          "U": "waiting for user", "X": "purging"}
ALARMS = {"R": "pump was reset (power interrupted)", "S": "motor stalled", "T": "safe-mode communication timeout",
          "E": "pumping program error", "O": "pumping program out of range"}
ERRORS = {"?": "command not recognised", "?NA": "command not applicable now", "?OOR": "value out of range",
          "?COM": "invalid communications packet", "?IGN": "command ignored (a phase is running)"}


@dataclass
class Reply:
    address: int
    status: str
    data: str


def crc16(data: bytes) -> int:
    """CRC-16/CCITT as the NE-1000 uses it (XMODEM variant: poly 0x1021, init 0)."""
    return binascii.crc_hqx(data, 0)


def safe_packet(data: bytes) -> bytes:
    """Frame `data` for safe mode."""
    return b"\x02" + bytes([len(data) + 4]) + data + crc16(data).to_bytes(2, "big") + b"\x03"


@dataclass
class NE1000Pump:
    link: SerialLink
    address: int = 0
    diameter_mm: float = 4.61
    max_flow_ul_s: float = 20.0
    version: str = ""
    safe_mode: bool = False
    drop_ul: float = 4.7  # volume pushed per drop when no detector tells detachment (uL)
    detector: object = None  # optional callable -> bool: a light barrier read elsewhere
    infused_ul: float = 0.0

    def connect(self) -> "NE1000Pump":
        if not self.link.is_open:
            self.link.open()
        self.version = self.send("VER").data
        if not self.version.startswith("NE"):
            raise DeviceError(f"{self.link.name}: not a New Era pump (VER answered {self.version!r})")
        self.send(f"DIA {self.diameter_mm:.4g}")
        return self

    def _exchange(self, cmd: str, tx_safe: bool | None = None, rx_safe: bool | None = None) -> bytes:
        data = f"{self.address}{cmd}".encode()
        tx_safe = self.safe_mode if tx_safe is None else tx_safe
        rx_safe = tx_safe if rx_safe is None else rx_safe
        if not rx_safe:
            if tx_safe:
                self.link.write(safe_packet(data))
                raw = self.link.read_until(b"\x03")
                if not raw.startswith(b"\x02") or len(raw) < 4:
                    raise DeviceError(f"{self.link.name}: malformed reply {raw!r} to {cmd!r}")
                return raw[1:]
            raw = self.link.request(data + b"\r", b"\x03")
            if not raw.startswith(b"\x02") or len(raw) < 4:
                raise DeviceError(f"{self.link.name}: malformed reply {raw!r} to {cmd!r}")
            return raw[1:]
        with self.link.transaction():
            unsolicited = self.link.read_available()  # safe mode's auto-alarm packets arrive unasked
            if b"A?" in unsolicited:
                code = unsolicited[unsolicited.index(b"A?") + 2:][:1].decode(errors="replace")
                raise DeviceError(f"{self.link.name}: alarm A?{code} ({ALARMS.get(code, 'unknown alarm')}) "
                                  f"reported by the pump before {cmd!r} was sent")
            self.link.write(safe_packet(data))
            head = self.link.read_exact(2)
            if head[0:1] != b"\x02" or head[1] < 5:
                raise DeviceError(f"{self.link.name}: malformed safe-mode header {head!r} to {cmd!r}")
            rest = self.link.read_exact(head[1] - 1)
            body, crc, etx = rest[:-3], rest[-3:-1], rest[-1:]
            if etx != b"\x03":
                raise DeviceError(f"{self.link.name}: safe-mode packet without ETX: {head + rest!r}")
            if int.from_bytes(crc, "big") != crc16(body):
                raise DeviceError(f"{self.link.name}: CRC mismatch in the reply to {cmd!r} ({head + rest!r}); "
                                  "the line is corrupted")
            return body

    def enable_safe_mode(self, watchdog_s: int) -> None:
        """Switch the pump to safe mode with a communication watchdog of `watchdog_s` s (1-255).

        SAF is always sent safe-framed; the pump answers in the framing of the mode it enters.
        """
        if not 1 <= watchdog_s <= 255:
            raise SafetyLimitError(f"watchdog {watchdog_s} s is outside 1..255 s")
        self.send(f"SAF{watchdog_s}", tx_safe=True, rx_safe=True)
        self.safe_mode = True

    def disable_safe_mode(self) -> None:
        self.send("SAF0", tx_safe=True, rx_safe=False)
        self.safe_mode = False

    def send(self, cmd: str, tx_safe: bool | None = None, rx_safe: bool | None = None) -> Reply:
        body = self._exchange(cmd, tx_safe, rx_safe).decode(errors="replace")
        addr, rest = int(body[:2]), body[2:]
        if rest.startswith("A?"):
            code = rest[2:3]
            raise DeviceError(f"{self.link.name}: alarm A?{code} ({ALARMS.get(code, 'unknown alarm')}) after {cmd!r}")
        status, data = rest[:1], rest[1:]
        if data in ERRORS:
            raise DeviceError(f"{self.link.name}: {cmd!r} refused: {data} ({ERRORS[data]})")
        return Reply(addr, status, data)

    def check_rate(self, rate_ul_s: float) -> None:
        """SafetyLimitError unless 0 < rate_ul_s <= max_flow_ul_s; touches no device."""
        if not (math.isfinite(rate_ul_s) and 0 < rate_ul_s <= self.max_flow_ul_s):
            raise SafetyLimitError(f"flow {rate_ul_s} uL/s is outside (0, {self.max_flow_ul_s}] uL/s")

    def dispense(self, volume_ul: float, rate_ul_s: float, timeout_s: float = 120.0) -> float:
        """Infuse `volume_ul` at `rate_ul_s` and wait; returns the infused volume reported (uL).

        A drop the detector saw fall meanwhile is not counted for the next `dispense_drop` (its
        reading is taken and dropped): the drops formed while priming are discarded.
        """
        infused = self._infuse(volume_ul, rate_ul_s, timeout_s)
        if self.detector is not None:
            self.detector()
        return infused

    def _infuse(self, volume_ul: float, rate_ul_s: float, timeout_s: float = 120.0) -> float:
        """Infuse `volume_ul` (uL) at `rate_ul_s` (uL/s) and wait; returns the infused volume reported (uL)."""
        if not (math.isfinite(volume_ul) and volume_ul > 0):
            raise SafetyLimitError(f"dispense volume must be positive, got {volume_ul} uL")
        self.check_rate(rate_ul_s)
        self.send("CLD INF")
        self.send("DIR INF")
        self.send(f"RAT {rate_ul_s * 60:.4g}UM")
        self.send(f"VOL {volume_ul:.4g}")
        self.send("RUN")
        t0 = time.monotonic()
        while True:
            r = self.send("DIS")
            if r.status == "S":
                return float(r.data.split("W")[0].lstrip("I"))
            if r.status not in ("I", "W"):
                raise DeviceError(f"{self.link.name}: pump {STATUS.get(r.status, r.status)!r} during a dispense")
            if time.monotonic() - t0 > timeout_s:
                self.stop()
                raise DeviceError(f"{self.link.name}: dispense did not finish in {timeout_s} s; stopped")
            time.sleep(0.02)

    def stop(self) -> None:
        """Stop pumping and confirm it (STP, then a status query answering stopped or paused).

        Raises StopNotConfirmed when the pump did not say it stopped; when the port itself failed
        that error's cause is the LinkLost (reopen with `reconnect()` and stop again).
        """
        try:
            self.send("STP")
            r = self.send("")  # a status query
        except DeviceError as exc:
            raise StopNotConfirmed(f"{self.link.name}: stop not confirmed ({exc}); the pump may still be infusing: "
                                   "press STOP on the pump") from exc
        if r.status not in ("S", "P"):
            raise StopNotConfirmed(f"{self.link.name}: after STP the pump reports "
                                   f"{STATUS.get(r.status, r.status)!r}, not stopped; press STOP on the pump")

    abort = stop

    def reconnect(self, attempts: int = 2, wait_s: float = 0.1) -> None:
        """Close and reopen the port (LinkLost if it stays away); the pump keeps its settings."""
        self.link.reconnect(attempts=attempts, wait_s=wait_s)

    def prime(self, volume_ul: float = 5.0, rate_ul_s: float = 5.0) -> float:
        """Push liquid through the tubing and cannula (the drops formed are discarded)."""
        return self.dispense(volume_ul, rate_ul_s)

    def dispense_drop(self, step_ul: float = 0.1, rate_ul_s: float = 2.0, max_ul: float = 15.0,
                      detached=None) -> float:
        """Form one drop; returns the volume pushed (uL).

        With a detector (`detached` or the pump's `detector`: a callable returning True once the
        drop fell) the pump advances `step_ul` at a time until it reports; without one it pushes
        the rig's nominal `drop_ul` (the NE-1000 has no input the driver can poll for it).
        """
        det = detached or self.detector
        if det is None:
            if self.drop_ul > max_ul:
                raise SafetyLimitError(f"{self.link.name}: nominal drop {self.drop_ul} uL exceeds max_ul {max_ul}")
            self._infuse(self.drop_ul, rate_ul_s)
            return self.drop_ul
        pushed = 0.0
        while pushed < max_ul:
            self._infuse(step_ul, rate_ul_s)
            pushed += step_ul
            if det():
                return pushed
        self.stop()
        raise DeviceError(f"{self.link.name}: no drop detached after {max_ul} uL; check the cannula and the detector")

    def set(self, volume_ul: float, rate_ul_s: float | None = None):
        """Dispense `volume_ul` (at `rate_ul_s`, default the maximum flow); returns a done Status."""
        from .devices import Status

        return Status.run(lambda: self.dispense(volume_ul, rate_ul_s or self.max_flow_ul_s))

    def read(self) -> dict:
        """Named values with timestamps (time.time()): pump status and volume infused (uL)."""
        r = self.send("DIS")
        t = time.time()
        infused = float(r.data.split("W")[0].lstrip("I") or 0.0) if r.data.startswith("I") else float("nan")
        return {"status": {"value": STATUS.get(r.status, r.status), "timestamp": t},
                "infused_ul": {"value": infused, "timestamp": t}}

    def data_keys(self) -> dict:
        """What `read()` returns, key by key (no device I/O)."""
        from .devices import data_key

        return {"status": data_key("string"), "infused_ul": data_key("number", "uL")}

    def describe(self) -> dict:
        """What the driver knows without asking the pump (the firmware as read at connect)."""
        return {"backend": "ne1000", "port": self.link.url, "firmware": self.version, "address": self.address,
                "diameter_mm": self.diameter_mm, "max_flow_ul_s": self.max_flow_ul_s,
                "drop": "until the detector reports" if self.detector else f"nominal {self.drop_ul:g} uL"}

    def probe(self) -> dict:
        """What the connected pump reports now (for `rig check`): its state and volume infused (uL)."""
        r = self.read()
        return {"state": r["status"]["value"], "infused_ul": r["infused_ul"]["value"]}

    def close(self) -> None:
        self.link.close()


def from_rig_file(spec, url: str | None, log_path=None) -> NE1000Pump:
    """The NE-1000 of a rig file's `dispenser:` section (config.DispenserSpec) on port `url`, at
    9600 baud (the pump's default) unless the section sets `baudrate`."""
    baud = spec.baudrate if "baudrate" in spec.model_fields_set else 9600
    return NE1000Pump(SerialLink(url, "pump", baud, spec.timeout_s, log_path=log_path),
                      diameter_mm=spec.syringe.inner_diameter_mm, max_flow_ul_s=spec.syringe.max_flow_ul_s)


register_backend("dispenser", "ne1000", from_rig_file, "New Era NE-1000 syringe pump (RS-232)")
