"""labkit: droplet-impact lab toolkit.

Runs the rig (syringe dispenser, pulsed LEDs, Photron camera exports), calibrates the images and
reconstructs each frame's 3D gas-liquid interface with a PIFu network trained on synthetic
renderings of glare-point shadowgraphs (Dreisbach et al. 2023). Every result goes to one HDF5
session file.
"""

__version__ = "0.1.0"
