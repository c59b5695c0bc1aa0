"""Progress bars for every long stage (tqdm), quiet enough for log files.

In a terminal the bar redraws as usual; when stderr goes to a file or a pipe (Snakemake's
``log:`` files) it redraws at most every 10 s, so a log keeps a readable trail.
"""

from __future__ import annotations

import sys

from tqdm import tqdm


def bar(iterable=None, **kwargs) -> tqdm:
    """``tqdm(iterable, **kwargs)`` with a redraw interval that suits where stderr goes."""
    if not sys.stderr.isatty():
        kwargs.setdefault("mininterval", 10.0)
    kwargs.setdefault("dynamic_ncols", True)
    return tqdm(iterable, **kwargs)
