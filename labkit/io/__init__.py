"""File formats: Photron exports (`photron`, `photron_write`, `cih`) and the HDF5 session store (`session`).

    rec = labkit.io.open_export("drop.cihx")     # .cih/.cihx + .mraw, or an image sequence
    frame = rec[0]                               # (H, W) or (H, W, 3) counts
"""

from .._lazy import lazy_names

__getattr__, __dir__, __all__ = lazy_names(__name__, {
    "open_export": ".photron:open",
    "find_partner_files": ".photron:find_partner_files",
    "Recording": ".photron:Recording",
    "PhotronHeader": ".cih:PhotronHeader",
    "read_header": ".cih:read_header",
    "write_export": ".photron_write:write",
    "write_sequence": ".photron_write:write_sequence",
    "MrawWriter": ".photron_write:MrawWriter",
    "Session": ".session:Session",
})
