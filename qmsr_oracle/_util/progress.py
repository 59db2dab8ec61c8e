"""Progress bars on stderr (tqdm).

The library draws a bar wherever its caller asks (``progress=True``). The
command line asks only when :func:`interactive` says stderr is watched live
(a terminal, or a Jupyter kernel where tqdm draws a widget): with stderr
redirected to a file or a pipe it draws nothing, so no ``\\r`` redraws end
up in logs.
"""

from __future__ import annotations

import sys

from tqdm.auto import tqdm

__all__ = ["progress_bar", "interactive"]


def interactive(stream=None) -> bool:
    """Whether progress drawn on ``stream`` (default stderr) is seen live."""
    stream = sys.stderr if stream is None else stream
    try:
        if stream.isatty():
            return True
    except (AttributeError, ValueError):
        return False
    return "ipykernel" in sys.modules


def progress_bar(*, total=None, desc="", unit="it", enable=True):
    """A tqdm bar on stderr; a no-op bar when ``enable`` is false."""
    return tqdm(total=total, desc=desc, unit=unit, disable=not enable, file=sys.stderr,
                leave=False, dynamic_ncols=True, mininterval=0.5)
