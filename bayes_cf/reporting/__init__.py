"""Reports: one self-contained HTML file and its Markdown twin, from a grid's or a fit's folder."""

__all__ = ["build_report"]


def build_report(directory, out=None, title=None) -> dict:
    """See :func:`bayes_cf.reporting.build.build_report`."""
    from bayes_cf.reporting.build import build_report as _build

    return _build(directory, out=out, title=title)
