"""Moved to `labkit.campaign.report`; this name stays so that existing imports keep working."""

from .campaign.report import collect, group, write_report  # noqa: F401
