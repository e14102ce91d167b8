"""LED trigger on a BNC 575 / Quantum Composers 9520 pulse/delay generator (SCPI subset).

One output channel per LED (red, green, blue backlight), each with a pulse width and a delay
after T0. T0 is either triggered by the camera's frame sync (`:PULSE0:TRIG:MOD TRIG`) or runs as
the master at the frame rate. Each LED's pulse-width and duty limits (rig settings; there is no
public datasheet for them) are checked before anything is sent: duty = width x frame rate.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from ..errors import DeviceError, SafetyLimitError
from .backends import register_backend
from .errors import LinkLost, StopNotConfirmed
from .serial_link import SerialLink

SCPI_ERRORS = {1: "incorrect prefix", 2: "missing command keyword", 3: "invalid command keyword",
               4: "missing parameter", 5: "invalid parameter", 6: "query only", 7: "no query form",
               8: "unavailable in this state (configure while stopped)", 9: "value out of bounds"}


@dataclass
class LedChannel:
    """One LED on a generator channel; limits in s and as a duty fraction."""

    channel: int
    width_s: float = 20e-6
    delay_s: float = 0.0
    max_width_s: float = 50e-6
    max_duty: float = 0.5
    enabled: bool = True


@dataclass
class PulseGenerator:
    link: SerialLink
    idn: str = ""

    def connect(self) -> "PulseGenerator":
        if not self.link.is_open:
            self.link.open()
        self.idn = self.link.request(b"*IDN?\r\n", b"\r\n").decode(errors="replace")
        if "," not in self.idn:
            raise DeviceError(f"{self.link.name}: unexpected identification {self.idn!r}")
        return self

    def set(self, key: str, value) -> None:
        cmd = f"{key} {value}"
        reply = self.link.request(cmd.encode() + b"\r\n", b"\r\n").decode(errors="replace").strip()
        if reply != "ok":
            code = int(reply[1:]) if reply.startswith("?") and reply[1:].isdigit() else -1
            raise DeviceError(f"{self.link.name}: {cmd!r} refused: {reply} ({SCPI_ERRORS.get(code, 'unknown reply')})")

    def query(self, key: str) -> str:
        reply = self.link.request(f"{key}?".encode() + b"\r\n", b"\r\n").decode(errors="replace").strip()
        if reply.startswith("?"):
            code = int(reply[1:]) if reply[1:].isdigit() else -1
            raise DeviceError(f"{self.link.name}: query {key}? refused: {reply} ({SCPI_ERRORS.get(code, '')})")
        return reply

    def close(self) -> None:
        self.link.close()


@dataclass
class LedTrigger:
    """The rig's LEDs on a pulse generator."""

    gen: PulseGenerator
    leds: dict = field(default_factory=dict)  # name -> LedChannel
    fps: float = 7500.0
    master: bool = False  # True: T0 runs at fps; False: T0 triggered by the camera's sync

    def connect(self) -> "LedTrigger":
        """Open the generator, identify it, and switch every LED off (a trigger starts dark)."""
        self.gen.connect()
        self.all_off()
        return self

    def reconnect(self, attempts: int = 2, wait_s: float = 0.1) -> None:
        """Close and reopen the port (LinkLost if it stays away); the outputs are left as they are."""
        self.gen.link.reconnect(attempts=attempts, wait_s=wait_s)

    def close(self) -> None:
        self.gen.close()

    def trigger(self):
        """Arm T0 (the LEDs pulse on each frame sync); returns a done Status."""
        from .devices import Status

        return Status.run(self.arm)

    def check(self, settings: dict | None = None) -> None:
        """Refuse widths or duties beyond each LED's limits (nothing is sent)."""
        for name, led in self.leds.items():
            w = (settings or {}).get(name, {}).get("width_s", led.width_s)
            if not 0 < w <= led.max_width_s:
                raise SafetyLimitError(f"LED {name}: pulse width {w * 1e6:.2f} us exceeds its limit "
                                       f"{led.max_width_s * 1e6:.2f} us (rig file leds.{name}.max_width_us)")
            duty = w * self.fps
            if duty > led.max_duty:
                raise SafetyLimitError(f"LED {name}: duty {100 * duty:.1f} % (width x {self.fps:g} fps) exceeds its "
                                       f"limit {100 * led.max_duty:.1f} % (rig file leds.{name}.max_duty)")
            if duty >= 1.0:
                raise SafetyLimitError(f"LED {name}: a {w * 1e6:.1f} us pulse does not fit in a frame period")

    def configure(self, settings: dict | None = None) -> dict:
        """Disarm, apply widths/delays (after `check`), read them back; returns the read-back values."""
        self.check(settings)
        self.disarm()
        g = self.gen
        g.set(":PULSE0:MOD", "NORM")
        if self.master:
            g.set(":PULSE0:TRIG:MOD", "DIS")
            g.set(":PULSE0:PER", f"{1.0 / self.fps:.9g}")
        else:
            g.set(":PULSE0:TRIG:MOD", "TRIG")
            g.set(":PULSE0:TRIG:EDG", "RIS")
        readback = {}
        for name, led in self.leds.items():
            s = (settings or {}).get(name, {})
            w, d, on = s.get("width_s", led.width_s), s.get("delay_s", led.delay_s), s.get("enabled", led.enabled)
            n = led.channel
            g.set(f":PULSE{n}:WIDT", f"{w:.9g}")
            g.set(f":PULSE{n}:DEL", f"{d:.9g}")
            g.set(f":PULSE{n}:SYNC", "T0")
            g.set(f":PULSE{n}:STAT", "1" if on else "0")
            readback[name] = {"width_s": float(g.query(f":PULSE{n}:WIDT")),
                              "delay_s": float(g.query(f":PULSE{n}:DEL")),
                              "enabled": g.query(f":PULSE{n}:STAT") in ("1", "ON")}
            if abs(readback[name]["width_s"] - w) > 1e-9:
                raise DeviceError(f"LED {name}: width read back as {readback[name]['width_s']} s, set {w} s")
        return readback

    def arm(self) -> None:
        self.gen.set(":PULSE0:STAT", "1")

    def disarm(self) -> None:
        self.gen.set(":PULSE0:STAT", "0")

    def all_off(self, confirm_s: float = 3.0) -> None:
        """Stop T0 and disable every LED channel; used on every fault and on exit.

        Every off command is sent even when an earlier reply is bad (a garbled `ok` must not
        leave a channel on), then the states are read back until all are off or `confirm_s`
        has passed. Raises StopNotConfirmed if it cannot confirm the LEDs are off, LinkLost at once
        when the port itself fails (nothing more can be sent on it).
        """
        link = self.gen.link
        chans = [0] + [led.channel for led in self.leds.values()]
        t_end = time.monotonic() + confirm_s
        last = ""
        with link.transaction():
            for n in chans:  # all first: a bad reply must not keep a later channel on
                link.write(f":PULSE{n}:STAT 0\r\n".encode())
            while True:
                try:
                    states = self._read_states(chans, t_end)
                    on = [n for n, v in states.items() if v not in ("0", "OFF")]
                    if not on:
                        return
                    last = f"read back as on: channel(s) {on} ({states})"
                    for n in on:
                        link.write(f":PULSE{n}:STAT 0\r\n".encode())
                except LinkLost:
                    raise
                except DeviceError as exc:
                    last = str(exc)
                if time.monotonic() > t_end:
                    raise StopNotConfirmed(f"{link.name}: LEDs not confirmed off within {confirm_s:g} s ({last}); "
                                           "switch the pulse generator's outputs off by hand")
                time.sleep(0.05)

    def _read_states(self, chans: list[int], t_end: float) -> dict:
        """Query every channel's STAT at once (pipelined) and read the answers in order, skipping
        the `ok`/`?n` replies of earlier commands that may still be on their way."""
        link = self.gen.link
        for n in chans:
            link.write(f":PULSE{n}:STAT?\r\n".encode())
        values = []
        while len(values) < len(chans):
            left = t_end - time.monotonic()
            if left <= 0:
                raise DeviceError(f"{link.name}: {len(values)} of {len(chans)} state queries answered")
            line = link.read_until(b"\r\n", timeout_s=min(left, 2 * link.timeout_s)).decode(errors="replace").strip()
            if line == "ok" or line.startswith("?"):
                continue
            values.append(line)
        return dict(zip(chans, values))

    def read(self) -> dict:
        """Named values with timestamps (time.time()): T0 running and each LED's width (s), enabled."""
        g = self.gen
        t = time.time()
        out = {"running": {"value": g.query(":PULSE0:STAT") in ("1", "ON"), "timestamp": t}}
        for name, led in self.leds.items():
            out[f"{name}_width_s"] = {"value": float(g.query(f":PULSE{led.channel}:WIDT")), "timestamp": time.time()}
            out[f"{name}_enabled"] = {"value": g.query(f":PULSE{led.channel}:STAT") in ("1", "ON"),
                                      "timestamp": time.time()}
        return out

    def data_keys(self) -> dict:
        """What `read()` returns, key by key, for the configured LEDs (no device I/O)."""
        from .devices import data_key

        out = {"running": data_key("boolean")}
        for name in self.leds:
            out[f"{name}_width_s"] = data_key("number", "s")
            out[f"{name}_enabled"] = data_key("boolean")
        return out

    def describe(self) -> dict:
        """What the driver knows without asking the generator (its identification as read at connect)."""
        return {"backend": "pulsegen", "port": self.gen.link.url, "idn": self.gen.idn, "fps": self.fps,
                "master": self.master, "leds": {n: {"channel": c.channel, "max_width_s": c.max_width_s,
                                                    "max_duty": c.max_duty} for n, c in self.leds.items()}}

    def probe(self) -> dict:
        """What the connected generator reports now (for `rig check`): T0 running, and per LED its
        channel, pulse width (us), width limit (us) and duty limit."""
        g = self.gen
        return {"running": g.query(":PULSE0:STAT") in ("1", "ON"),
                "channels": {n: {"channel": c.channel, "width_us": float(g.query(f":PULSE{c.channel}:WIDT")) * 1e6,
                                 "limit_us": c.max_width_s * 1e6, "max_duty": c.max_duty}
                             for n, c in self.leds.items()}}

    def stop(self) -> None:
        """Every LED off, confirmed (`all_off`)."""
        self.all_off()


def from_rig_file(spec, url: str | None, log_path=None) -> LedTrigger:
    """The LEDs of a rig file's `leds:` section (config.LedsSpec) on a pulse generator at port `url`."""
    gen = PulseGenerator(SerialLink(url, "pulse generator", spec.baudrate, spec.timeout_s, log_path=log_path))
    return LedTrigger(gen, {n: LedChannel(c.channel, c.width_us * 1e-6, c.delay_us * 1e-6, c.max_width_us * 1e-6,
                                          c.max_duty) for n, c in spec.channels.items()},
                      fps=spec.fps, master=spec.master)


register_backend("leds", "pulsegen", from_rig_file, "BNC 575 / Quantum Composers 9520 pulse generator (SCPI)")
