"""The analysis layer over a session: calibrate, measure and reconstruct its recordings.

Each function takes a `labkit.io.session.Session`, stores its results in the session's HDF5
groups and returns them as plain dicts.
"""
