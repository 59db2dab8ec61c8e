"""Output files: checked before any work, written atomically, user's permissions.

One place for every file the toolkit writes (caches, statistics, targets,
reports):

* :func:`check_out_file` / :func:`check_out_dir` check, before any work
  starts, that an output path can be written: a file path must not be a
  folder (or a device), its folder must exist and accept new files; a report
  folder must not be a file, and it or its nearest existing ancestor must
  accept new files. The check creates nothing that outlives it (a probe file
  is made and removed at once), so a command that fails later leaves no
  trace.
* :func:`atomic_output` yields a temporary name ``.<name>.<random>.tmp``
  beside the target and renames it over the target once the body succeeds
  (``os.replace``: readers see the old file or the new one, never half of
  one). The temporary file is created with mode ``0o666`` masked by the
  umask, as ``open()`` would create the target itself (``tempfile.mkstemp``
  would give ``0o600``). On any failure, Ctrl-C included, the temporary file
  is removed, and an ``OSError`` becomes :class:`OutputError` naming the
  user's path, never the temporary one.
"""

from __future__ import annotations

import contextlib
import errno
import os
import pathlib
import re
import secrets
import sys

__all__ = ["OutputError", "os_error_reason", "check_out_file", "check_out_dir", "atomic_output", "temp_name",
           "create_h5", "commit", "announce_replacements", "replacing_silently"]


class OutputError(OSError):
    """An output path that cannot be written (one line, naming the user's path)."""


def os_error_reason(exc: BaseException) -> str:
    """The OS's reason in an ``OSError``, without file names (h5py's messages bury it, and name the temporary file)."""
    text = str(exc)
    m = re.search(r"errno = (\d+)", text)
    if m and int(m.group(1)):
        return os.strerror(int(m.group(1)))
    m = re.search(r"error message = '([^']*)'", text)
    if m:
        return m.group(1)
    if isinstance(exc, OSError) and exc.errno:
        return os.strerror(exc.errno)
    return type(exc).__name__


def temp_name(out: pathlib.Path) -> pathlib.Path:
    """A fresh temporary name beside ``out`` (hidden, random, ``.tmp``)."""
    return out.with_name(f".{out.name}.{secrets.token_hex(6)}.tmp")


def _probe(folder: pathlib.Path, *, what: str, user_path) -> None:
    """Create and remove a file in ``folder``; raise :class:`OutputError` if that fails."""
    probe = folder / f".qmsr-oracle-probe.{secrets.token_hex(6)}"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as exc:
        raise OutputError(f"{what} {user_path}: cannot create files in {folder} ({os_error_reason(exc)})") from None
    os.close(fd)
    os.unlink(probe)


def check_out_file(out, *, what: str = "`--out`") -> pathlib.Path:
    """Check that the file ``out`` can be written (replaced atomically); create nothing.

    Raises :class:`OutputError` when ``out`` is a folder or not a regular
    file, when its folder does not exist, or when no file can be created
    there (read-only file system, permissions, ``/proc``).

    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     check_out_file(tmp)
    Traceback (most recent call last):
    ...
    qmsr_oracle._util.atomic.OutputError: `--out` ... is a folder; give a file name
    """
    out = pathlib.Path(out)
    if out.is_dir():
        raise OutputError(f"{what} {out} is a folder; give a file name")
    if out.exists() and not out.is_file():
        raise OutputError(f"{what} {out} is not a regular file")
    parent = out.parent
    if not parent.exists():
        raise OutputError(f"{what} {out}: folder {parent} does not exist")
    if not parent.is_dir():
        raise OutputError(f"{what} {out}: {parent} is not a folder")
    _probe(parent, what=what, user_path=out)
    return out


def check_out_dir(out, *, what: str = "`--out`", parents: bool = False) -> pathlib.Path:
    """Check that files can be written into the folder ``out``; create nothing.

    The folder rule: ``out`` may not exist yet, but its parent must (an
    output creates at most its last missing path component, so a typo does
    not build a tree); a missing parent is refused in one line. ``parents``
    (the data home only, not a user's output) allows any number of missing
    folders: the nearest existing ancestor must then accept new files.
    """
    out = pathlib.Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{what} {out} is a file, not a folder")
    probe = out
    if not parents and not out.exists() and not out.parent.exists():
        raise OutputError(f"{what} {out}: folder {out.parent} does not exist (an output creates only its own "
                          "folder, not its parents)")
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise OutputError(f"{what} {out}: {probe} is not a folder")
    _probe(probe, what=what, user_path=out)
    return out


def _output_error(exc: BaseException, out: pathlib.Path) -> OutputError:
    if getattr(exc, "errno", None) == errno.EISDIR or out.is_dir():
        return OutputError(f"{out} is a folder; give a file name")
    return OutputError(f"cannot write {out} ({os_error_reason(exc)})")


def create_h5(tmp: pathlib.Path, out: pathlib.Path):
    """``h5py.File(tmp, "x")`` (umask permissions); a failure names ``out``, not ``tmp``."""
    import h5py

    try:
        return h5py.File(tmp, "x")
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise _output_error(exc, out) from None


#: Where "replaced OUT" goes when an output replaces an existing file (None: silent; the command line sets it).
_REPLACE_NOTICE = {"prefix": None}


def announce_replacements(prefix: str | None = "qmsr-oracle") -> None:
    """Say ``PREFIX: replaced OUT`` on stderr whenever :func:`commit` replaces an existing file (None: stop)."""
    _REPLACE_NOTICE["prefix"] = prefix


@contextlib.contextmanager
def replacing_silently():
    """Within: :func:`commit` replaces files without its notice (a rewrite the caller has announced itself)."""
    saved = _REPLACE_NOTICE["prefix"]
    _REPLACE_NOTICE["prefix"] = None
    try:
        yield
    finally:
        _REPLACE_NOTICE["prefix"] = saved


def commit(tmp: pathlib.Path, out: pathlib.Path) -> pathlib.Path:
    """Rename the finished ``tmp`` over ``out`` (atomic); a failure names ``out``, not ``tmp``.

    Replacing an existing file says so (one line on stderr) once the command
    line asked for it (:func:`announce_replacements`).
    """
    if out.is_dir():
        raise OutputError(f"{out} is a folder; give a file name")
    existed = out.exists()
    try:
        os.replace(tmp, out)
    except OSError as exc:
        raise _output_error(exc, out) from None
    if existed and _REPLACE_NOTICE["prefix"] is not None:
        print(f"{_REPLACE_NOTICE['prefix']}: replaced {out}", file=sys.stderr)
    return out


@contextlib.contextmanager
def atomic_output(out, *, tmp=None):
    """Yield a temporary path beside ``out``; rename it to ``out`` on success.

    ``tmp``: the temporary path to use instead of a fresh random one (on the
    same file system as ``out``; a file left there by a killed run is
    replaced). A streamed output keeps it in the run's journal folder
    (:mod:`qmsr_oracle.execution.journal`), so that a killed run leaves no stray
    temporary file beside ``out`` and its partial output goes with the
    journal.

    The body writes the temporary path (``h5py.File(tmp, "w")``,
    ``tmp.write_text(...)``, ``savefig(tmp)``). The file gets the user's
    umask permissions. Any failure removes the temporary file; an ``OSError``
    (disk full, permissions, a folder in the way) is raised again as
    :class:`OutputError` naming ``out``.

    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     target = pathlib.Path(tmp) / "a.txt"
    ...     with atomic_output(target) as t:
    ...         _ = t.write_text("new")
    ...     target.read_text(), sorted(p.name for p in pathlib.Path(tmp).iterdir())
    ('new', ['a.txt'])
    """
    out = pathlib.Path(out)
    given = tmp is not None
    tmp = pathlib.Path(tmp) if given else temp_name(out)
    try:
        if given:
            tmp.unlink(missing_ok=True)
        # created as open() creates files: 0o666 & ~umask
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        os.close(fd)
        yield tmp
        commit(tmp, out)
    except OutputError:
        tmp.unlink(missing_ok=True)
        raise
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise _output_error(exc, out) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise

