"""File formats: Photron exports (`photron`) and the HDF5 session store (`session`)."""
