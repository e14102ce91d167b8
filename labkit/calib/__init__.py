"""Calibration and drop measurement: crosstalk matrix, substrate line, pixel scale, V_GT, U0,
contact, We/Re/Oh/Bo, contact angles (plain functions on frames; the session-level workflows are
`labkit.analysis`)."""

from .._lazy import lazy_names

__getattr__, __dir__, __all__ = lazy_names(__name__, {
    "Crosstalk": ".crosstalk:Crosstalk",
    "estimate_crosstalk": ".crosstalk:estimate_crosstalk",
    "SubstrateLine": ".substrate:SubstrateLine",
    "fit_substrate_line": ".substrate:fit_substrate_line",
    "scale_from_cannula": ".scale:scale_from_cannula",
    "Ellipse": ".drop:Ellipse",
    "fit_ellipse": ".drop:fit_ellipse",
    "drop_contour": ".drop:drop_contour",
    "DropMeasurement": ".drop:DropMeasurement",
    "measure_sequence": ".drop:measure_sequence",
    "dimensionless": ".drop:dimensionless",
    "measure_angles": ".angles:measure_angles",
})
