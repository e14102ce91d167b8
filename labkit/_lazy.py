"""Lazy public names for package `__init__`s, so that `import labkit` stays cheap (no torch, h5py,
cv2 until a name that needs them is used).

    __getattr__, __dir__, __all__ = lazy_names(__name__, {"open_recording": ".io.recording:open", ...})

Each value is "module:attribute" relative to the package (or "module" for a submodule itself).
lazy_loader (scientific-python) does the same for names kept as they are; labkit renames some
(`open_recording` is `labkit.io.recording.open`), hence these few lines.
"""

from __future__ import annotations

import importlib


def lazy_names(package: str, names: dict[str, str]):
    """(__getattr__, __dir__, __all__) for `package` that import each public name on first use."""

    def __getattr__(name: str):
        try:
            target = names[name]
        except KeyError:
            raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
        module, _, attr = target.partition(":")
        obj = importlib.import_module(module, package)
        if attr:
            obj = getattr(obj, attr)
        import sys

        setattr(sys.modules[package], name, obj)  # later lookups skip this function
        return obj

    def __dir__():
        import sys

        return sorted(set(vars(sys.modules[package])) | set(names))

    return __getattr__, __dir__, sorted(names)
