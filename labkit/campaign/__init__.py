"""Campaign-scale work on many session files: reprocessing on Dask and the campaign report.

    from labkit.campaign import reprocess, plan
    from labkit.campaign.report import write_report, write_html
"""

from .reprocess import Job, ReprocessResult, estimate, plan, reprocess  # noqa: F401
