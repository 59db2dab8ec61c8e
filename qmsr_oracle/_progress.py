"""Progress bars on stderr (tqdm), silent when disabled or not a terminal."""

from __future__ import annotations

import sys

from tqdm.auto import tqdm

__all__ = ["progress_bar"]


def progress_bar(*, total=None, desc="", unit="it", enable=True):
    """A tqdm bar on stderr; a no-op bar when ``enable`` is false."""
    return tqdm(total=total, desc=desc, unit=unit, disable=not enable, file=sys.stderr,
                leave=False, dynamic_ncols=True, mininterval=0.5)
