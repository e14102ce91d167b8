"""The rig's devices over pyserial: GRBL syringe dispenser, NE-1000 pump, BNC 575-style pulse
generator for the LEDs, the device protocols they implement (devices.py), the registry of the
backends a rig file's `backend:` names (backends.py), and the rig that opens them from a rig file."""

from .._lazy import lazy_names

__getattr__, __dir__, __all__ = lazy_names(__name__, {
    "Rig": ".rig:Rig",
    "open_rig": ".rig:open_rig",
    "register_backend": ".backends:register_backend",
    "SerialLink": ".serial_link:SerialLink",
    "GrblDispenser": ".grbl:GrblDispenser",
    "SyringeConfig": ".grbl:SyringeConfig",
    "NE1000Pump": ".ne1000:NE1000Pump",
    "PulseGenerator": ".pulsegen:PulseGenerator",
    "LedTrigger": ".pulsegen:LedTrigger",
    "Status": ".devices:Status",
    "Dispenser": ".devices:Dispenser",
    "Trigger": ".devices:Trigger",
    "Camera": ".devices:Camera",
    "Stage": ".devices:Stage",
})
