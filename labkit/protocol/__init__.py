"""Experiment protocols: the YAML schema, their expansion into units, the runner (journal,
resume, safe stop, operator prompts) and the plan checked before a run."""

from .._lazy import lazy_names

__getattr__, __dir__, __all__ = lazy_names(__name__, {
    "Protocol": ".schema:Protocol",
    "load_protocol": ".schema:load_protocol",
    "Unit": ".runner:Unit",
    "expand": ".runner:expand",
    "Runner": ".runner:Runner",
    "RunReport": ".runner:RunReport",
    "plan": ".plan:plan",
    "default_session_path": ".plan:default_session_path",
})
