"""labkit's error classes.

Every error a user can cause by bad input is a LabkitError whose message names the file, field or
value at fault and what was expected; the CLI prints that message without a traceback.
"""


class LabkitError(Exception):
    """Base class of every error labkit raises on purpose."""


class RecordingError(LabkitError):
    """A recording (any format) is missing, malformed or inconsistent, or no reader takes it."""


class PhotronFormatError(RecordingError):
    """A Photron export (.cih/.cihx/.mraw or image sequence) is missing, malformed or inconsistent."""


class SessionError(LabkitError):
    """The HDF5 session file is missing, of another format version, or asked for something absent."""


class ConfigError(LabkitError):
    """A rig file or protocol YAML does not validate; the message names the path in the file."""


class DeviceError(LabkitError):
    """A device did not answer, answered garbage, or reported a fault."""


class SafetyLimitError(LabkitError):
    """A command was refused before anything moved or lit because it exceeds a configured limit."""


class CalibrationError(LabkitError):
    """A calibration or measurement cannot be trusted from the given frames."""


class ModelError(LabkitError):
    """A model file or dataset is missing, incompatible or malformed."""
