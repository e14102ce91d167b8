"""File formats: recordings (`recording`: the reader interface and registry; readers `photron`,
`images`, `tiffstack`; `photron_write`, `cih`) and the HDF5 session store (`session`, `store`).

    rec = labkit.io.open_recording("drop.cihx")  # Photron, an image folder, a TIFF stack...
    frame = rec[0]                               # (H, W) or (H, W, 3) counts
"""

from .._lazy import lazy_names

__getattr__, __dir__, __all__ = lazy_names(__name__, {
    "open_recording": ".recording:open",
    "open_export": ".recording:open",
    "find_partner_files": ".photron:find_partner_files",
    "Recording": ".recording:Recording",
    "RecordingHeader": ".recording:RecordingHeader",
    "PhotronHeader": ".cih:PhotronHeader",
    "read_header": ".cih:read_header",
    "write_export": ".photron_write:write",
    "write_sequence": ".photron_write:write_sequence",
    "MrawWriter": ".photron_write:MrawWriter",
    "Session": ".session:Session",
})
