"""Names, units and descriptions of the surface quantities labkit measures per reconstructed frame
and per recording (labkit.analysis.surface computes them; labkit.io.session stores their units).

A plain table with no imports, so that the session store (the lowest layer) and the analysis
(above it) share one definition.
"""

from __future__ import annotations

#: per-frame quantities: name -> (unit, one-line description); the columns a run stores per frame
FRAME_QUANTITIES: dict[str, tuple[str, str]] = {
    "footprint_area_mm2": ("mm^2", "wetted footprint area: the mesh's section just above its base (0 when detached)"),
    "footprint_radius_mm": ("mm", "equivalent footprint radius sqrt(A / pi)"),
    "footprint_x_mm": ("mm", "footprint extent along x (in the image plane, across the camera axis)"),
    "footprint_y_mm": ("mm", "footprint extent along y (along the camera axis)"),
    "footprint_along_mm": ("mm", "footprint extent along the substrate's grooves (NaN: no groove azimuth known)"),
    "footprint_across_mm": ("mm", "footprint extent across the substrate's grooves (NaN: no groove azimuth known)"),
    "footprint_z_mm": ("mm", "height of the footprint section above the substrate z = 0"),
    "beta_x": ("1", "spreading ratio along x: footprint_x_mm / D0"),
    "beta_y": ("1", "spreading ratio along y: footprint_y_mm / D0"),
    "beta_A": ("1", "spreading ratio of the footprint area: sqrt(4 A / pi) / D0"),
    "apex_height_mm": ("mm", "apex height h: the highest point of the surface above z = 0"),
    "theta_mean_deg": ("deg", "contact angle around the whole contact line, mean over azimuth bins"),
    "theta_min_deg": ("deg", "contact angle around the contact line, smallest azimuth bin"),
    "theta_max_deg": ("deg", "contact angle around the contact line, largest azimuth bin"),
    "theta_std_deg": ("deg", "contact angle around the contact line, standard deviation over azimuth bins"),
    "detached": ("1", "True: no part of the surface touches the substrate (falling or rebounded drop)"),
    "components": ("1", "connected bodies of the surface (more than 1: break-up or satellites)"),
    "airborne": ("1", "bodies not touching the substrate"),
}

#: per-recording quantities: name -> (unit, one-line description); the run summary's "surface"
RECORDING_QUANTITIES: dict[str, tuple[str, str]] = {
    "beta_max": ("1", "maximum spreading ratio beta_A over the frames in contact"),
    "t_max_ms": ("ms", "time of beta_max after contact"),
    "beta_x_max": ("1", "maximum of beta_x"),
    "beta_y_max": ("1", "maximum of beta_y"),
    "t_contact_ms": ("ms", "time of the first frame with a footprint"),
    "U_cl_max_mm_s": ("mm/s", "fastest advance of the contact line, d(footprint_radius)/dt"),
    "sigma_U_cl_max_mm_s": ("mm/s", "finite-difference uncertainty of U_cl_max_mm_s"),
    "U_cl_min_mm_s": ("mm/s", "fastest recession of the contact line (most negative dr/dt)"),
    "sigma_U_cl_min_mm_s": ("mm/s", "finite-difference uncertainty of U_cl_min_mm_s"),
    "theta_adv_deg": ("deg", "advancing contact angle: mean theta_mean_deg over frames with dr/dt > 2 sigma"),
    "theta_adv_min_deg": ("deg", "smallest theta_mean_deg of the advancing frames"),
    "theta_adv_max_deg": ("deg", "largest theta_mean_deg of the advancing frames"),
    "theta_rec_deg": ("deg", "receding contact angle: mean theta_mean_deg over frames with dr/dt < -2 sigma"),
    "theta_rec_min_deg": ("deg", "smallest theta_mean_deg of the receding frames"),
    "theta_rec_max_deg": ("deg", "largest theta_mean_deg of the receding frames"),
    "outcome": ("", "deposition, rebound (the drop leaves the substrate), partial_rebound (a body leaves, "
                    "one stays) or no_contact"),
    "t_rest_ms": ("ms", "time after which the footprint radius stays within the rest tolerance of its "
                        "final value (None: not at rest by the last frame)"),
}

#: every surface quantity with its unit and description
QUANTITIES: dict[str, tuple[str, str]] = {**FRAME_QUANTITIES, **RECORDING_QUANTITIES}
