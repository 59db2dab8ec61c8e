"""The one error type of the feature cache: `CacheError`, a one-line message.

Every problem found in a cache (or a statistics file) is a `CacheError`
naming the file, the dataset or root attribute, and the row; `_reading` turns
whatever h5py or numpy raise on a damaged file into one.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import re

__all__ = ["CacheError"]

# Everything h5py or numpy may raise on a damaged file; converted to CacheError.
_READ_ERRORS = (OSError, RuntimeError, LookupError, TypeError, ValueError, ArithmeticError,
                MemoryError)


def _one_line(text) -> str:
    return re.sub(r"\s*[\r\n]+\s*", " ", str(text)).strip()


class CacheError(ValueError):
    """An invalid feature cache.

    ``str(err)`` is one line, for example
    ``invalid cache `x.h5`: `queries/text` row 17: non-finite value``.

    Parameters
    ----------
    reason : str
        What is wrong (newlines are folded into spaces).
    path : str or os.PathLike
        The file (keyword-only, like the location arguments below).
    dataset, row, expert, attribute : optional
        Where: stored as the attributes of the same names.

    Attributes
    ----------
    path : pathlib.Path
        The file.
    dataset : str or None
        The dataset at fault (HDF5 path without the leading ``/``), or the
        name of the root attribute at fault.
    row : int or None
        The row (index along axis 0) of `dataset` at fault.
    expert : int or None
        The expert index (axis 1 of ``candidates/experts``) at fault.
    attribute : str or None
        The root attribute at fault (``format``, ``version`` or ``experts``);
        None when the fault is in a dataset.
    """

    def __init__(self, reason, *, path, dataset=None, row=None, expert=None, attribute=None):
        self.path = pathlib.Path(path)
        self.dataset = attribute if attribute is not None else dataset
        self.attribute = attribute
        self.row = None if row is None else int(row)
        self.expert = None if expert is None else int(expert)
        where = ""
        if attribute is not None:
            where = f"attribute `{attribute}`: "
        elif dataset is not None:
            at = "" if row is None else f" row {self.row}"
            at += "" if expert is None else f" (expert {self.expert})"
            where = f"`{dataset}`{at}: "
        super().__init__(_one_line(f"invalid cache `{os.fspath(path)}`: {where}{reason}"))

    def __reduce__(self):  # picklable across joblib workers
        return _rebuild_cache_error, (str(self), self.path, self.dataset, self.row, self.expert,
                                      self.attribute)


def _invalid(path, reason, **where) -> CacheError:
    return CacheError(reason, path=path, **where)


def _rebuild_cache_error(message, path, dataset, row, expert, attribute):
    err = CacheError.__new__(CacheError)
    ValueError.__init__(err, message)
    err.path, err.dataset, err.row = path, dataset, row
    err.expert, err.attribute = expert, attribute
    return err


@contextlib.contextmanager
def _reading(path, dataset=None):
    """Turn any h5py/numpy failure inside the block into a `CacheError`."""
    try:
        yield
    except CacheError:
        raise
    except _READ_ERRORS as exc:
        reason = f"cannot read ({type(exc).__name__}: {exc})"
        raise _invalid(path, reason, dataset=dataset) from exc


