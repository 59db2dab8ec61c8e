"""One writer per output: an exclusive lock file beside it, holding the writer's pid (``fcntl.flock``).

``OUT`` is written by one qmsr-oracle at a time. :func:`lock_output` takes
``.OUT.lock`` beside ``OUT`` (created if absent) with a non-blocking
``flock``; a second writer finds it held and is refused at once
(:class:`LockHeld`: "another qmsr-oracle (pid N) is writing OUT"). The
kernel drops a ``flock`` when its process dies, SIGKILL included, so a lock
whose holder is gone is simply taken; when the file still names a pid that
no longer runs, the new holder says it took the lock over (one line on
stderr). A lock released normally (:meth:`OutputLock.release`, or at exit)
removes its file.

:func:`wait_lock` is the blocking form (the built-in data's generation: a
second first run waits, saying so once, then uses the finished file).
"""

from __future__ import annotations

import atexit
import errno
import fcntl
import os
import pathlib
import sys

__all__ = ["LockHeld", "OutputLock", "lock_output", "lock_path", "wait_lock", "release_all", "pid_alive"]

_HELD: list = []


class LockHeld(ValueError):
    """Another live process holds the lock (one line, exit 2)."""


def lock_path(out) -> pathlib.Path:
    """``.OUT.lock`` beside ``OUT``."""
    out = pathlib.Path(out)
    return out.with_name(f".{out.name}.lock")


def pid_alive(pid) -> bool:
    """Whether process ``pid`` runs (on this machine)."""
    try:
        pid = int(pid)
    except (TypeError, ValueError):
        return False
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _read_pid(fd) -> int | None:
    try:
        data = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
        return int(data) if data else None
    except (OSError, ValueError):
        return None


class OutputLock:
    """A held lock on ``path`` (a file holding the holder's pid)."""

    def __init__(self, path: pathlib.Path, fd: int, previous: int | None):
        self.path, self.fd, self.previous = path, fd, previous
        self.pid = os.getpid()

    @property
    def stale(self) -> bool:
        """The lock file named a process that no longer runs (its holder was killed)."""
        return self.previous is not None and self.previous != self.pid and not pid_alive(self.previous)

    def say_takeover(self) -> None:
        """The one-line notice that a stale lock was taken over (if it was)."""
        if self.stale:
            print(f"{getattr(self, 'command', 'qmsr-oracle')}: took over the lock of {getattr(self, 'out', self.path)} "
                  f"from pid {self.previous} (no longer running)", file=sys.stderr)

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            if self.pid == os.getpid():  # a forked child never removes its parent's lock
                try:
                    os.unlink(self.path)
                except OSError:
                    pass
            os.close(self.fd)
        finally:
            self.fd = None
            if self in _HELD:
                _HELD.remove(self)


def _open_locked(path: pathlib.Path, *, block: bool, on_wait=None) -> tuple[int, int | None]:
    """An fd of ``path`` holding its exclusive ``flock``, and the pid the file named before."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise
                holder = _read_pid(fd)
                if not block:
                    raise LockHeld(holder) from None
                if on_wait is not None:
                    on_wait(holder)
                    on_wait = None
                fcntl.flock(fd, fcntl.LOCK_EX)
            # the file may have been removed by its last holder between our open and our lock: try again
            try:
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            previous = _read_pid(fd)
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            return fd, previous
        except BaseException:
            try:
                os.close(fd)
            except OSError:
                pass
            raise


def lock_output(out, *, command: str = "qmsr-oracle", notice: bool = True) -> OutputLock:
    """Take the lock of the output ``out`` now, or raise :class:`LockHeld` naming the pid that holds it.

    A lock file left by a process that no longer runs is taken over, with a
    notice on stderr.
    """
    out = pathlib.Path(out)
    path = lock_path(out)
    try:
        fd, previous = _open_locked(path, block=False)
    except LockHeld as exc:
        holder = exc.args[0]
        raise LockHeld(f"another qmsr-oracle{'' if holder is None else f' (pid {holder})'} is writing {out}; "
                       "wait for it to finish, or stop it") from None
    lock = OutputLock(path, fd, previous)
    lock.out, lock.command = out, command
    _HELD.append(lock)
    if notice:
        lock.say_takeover()
    return lock


def wait_lock(path, *, on_wait=None) -> OutputLock:
    """Take the lock file ``path``, waiting while another process holds it (``on_wait(pid)`` once, first)."""
    path = pathlib.Path(path)
    fd, previous = _open_locked(path, block=True, on_wait=on_wait)
    lock = OutputLock(path, fd, previous)
    _HELD.append(lock)
    return lock


def release_all() -> None:
    """Release every lock this process holds (the command's end; at exit)."""
    for lock in list(_HELD):
        lock.release()


atexit.register(release_all)
