"""The journal of a long run: finished chunks kept beside the output, so that ``--resume`` continues it (issue 12 §5).

A run writing ``OUT`` (a file or a report folder) keeps ``OUT.journal/``
while it runs:

* ``manifest.json``: what the run is (command, the input's path and
  identity, :func:`qmsr_oracle.stats.cache_identity`, the options that
  change its numbers, and the chunk plan);
* ``chunk-NNNNNN.npz``: the result of task N (its arrays, and its other
  values as JSON; no pickle: ``np.load(allow_pickle=False)`` reads it back),
  written to a temporary name, flushed to disk and renamed (``os.replace``)
  once complete, so a chunk file is whole or absent, whatever killed the
  run (SIGKILL, power loss).

* ``.partial-N.h5``: the N-th output of a run that streams its output
  (``reduce --out``, ``solve --out``: each chunk's rows are written into it
  as the chunk arrives, :meth:`Journal.partial`), renamed to its path once
  complete. A killed run leaves it here, never beside the output; a resumed
  run writes it again from the start (the chunks come from the journal).

The final output is written atomically (:mod:`qmsr_oracle._util.atomic`) once
every chunk is done, and the journal is removed after it. Without
``--resume`` an existing journal is reported and the run refuses to start
(one line); with ``--resume`` the journal must record the same manifest,
else the run is refused (one line naming what differs); ``--resume`` with
no journal starts afresh (a notice on stderr). A write error while
journalling fails the run with one line and leaves the chunks already
written usable by ``--resume``.
"""

from __future__ import annotations

import io
import json
import os
import pathlib
import shutil
import sys

import numpy as np

from qmsr_oracle._util.atomic import OutputError, os_error_reason
from qmsr_oracle._util.lock import lock_output

__all__ = ["Journal", "JournalError", "journal_path", "partial_path", "encode_result", "decode_result", "kept_on_exit",
           "forget_open"]

#: The journals this process opened and has not removed (what an interrupted command says it kept).
_OPEN: list = []

JOURNAL_VERSION = 1


class JournalError(ValueError):
    """A journal that does not belong to this run, or one found without ``--resume`` (one line, exit 2)."""


def journal_path(out) -> pathlib.Path:
    """``OUT.journal`` beside ``OUT``."""
    out = pathlib.Path(out)
    return out.with_name(out.name + ".journal")


def partial_path(journal, out, n: int = 0):
    """Where a streamed output ``out`` is written until complete: :meth:`Journal.partial` when the journal lies
    beside ``out`` (None otherwise: a fresh temporary name beside ``out``; a rename never crosses file systems)."""
    if journal is None or not hasattr(journal, "partial"):
        return None
    if pathlib.Path(out).resolve().parent != journal.path.resolve().parent:
        return None
    return journal.partial(n)


def _canonical(obj):
    """``obj`` as JSON would give it back (tuples as lists, numpy scalars as numbers)."""
    return json.loads(json.dumps(obj, sort_keys=True, default=_default))


def _default(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, pathlib.Path):
        return str(x)
    raise TypeError(f"not JSON: {type(x).__name__}")


def encode_result(result: dict) -> bytes:
    """A task's result (a dict of arrays and JSON values) as ``.npz`` bytes, without pickle."""
    arrays, other = {}, {}
    for key, value in result.items():
        if isinstance(value, np.ndarray):
            if value.dtype.hasobject:
                raise TypeError(f"journal: result `{key}` is an object array")
            arrays["a_" + key] = value
        else:
            other[key] = value
    buf = io.BytesIO()
    np.savez(buf, __json__=np.array(json.dumps(other, default=_default)), **arrays)
    return buf.getvalue()


def decode_result(data) -> dict:
    """The dict :func:`encode_result` wrote (arrays bit for bit; ``allow_pickle=False``)."""
    with np.load(data, allow_pickle=False) as z:
        out = json.loads(str(z["__json__"]))
        out.update({name[2:]: z[name] for name in z.files if name.startswith("a_")})
    return out


#: The manifest's keys as the user knows them (the option that sets each); others are named as they are.
OPTION_NAMES = {
    "input": "--cache", "cache": "--cache", "input_identity": "the input's identity", "cache_identity":
    "the cache's identity", "input_kind": "the input's kind", "spaces": "--space", "solver": "--solver",
    "experts": "--experts", "split": "--split", "k": "k", "rng": "--seed", "seed": "--seed",
    "chunk_size": "--chunk-size", "options": "the surrogate's options", "max_candidates": "--max-candidates",
    "statistics": "the statistics reduction", "version": "qmsr-oracle version", "command": "the command",
    "outputs": "--out", "journal_version": "the journal format", "n_tasks": "the chunk count", "plan": "the chunk plan",
}

#: Manifest keys that say who writes, not what is written: never compared on ``--resume``.
UNCOMPARED = ("writer_pid",)


def option_name(key: str) -> str:
    """The option (or input) a manifest key records, as an error names it."""
    return OPTION_NAMES.get(key, f"`{key}`")


def _show(value) -> str:
    """A recorded value in one short line."""
    if value is None:
        return "(none)"
    if isinstance(value, str):
        return value
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return ",".join(value)
    text = json.dumps(value, sort_keys=True, default=_default)
    return text if len(text) <= 120 else text[:117] + "..."


#: The order a difference is reported in: what the user typed first, derived values (the plan) last.
_ORDER = ("command", "input", "cache", "input_kind", "input_identity", "cache_identity", "experts", "spaces", "solver",
          "split", "k", "rng", "seed", "options", "max_candidates", "chunk_size", "statistics", "version",
          "outputs", "journal_version", "n_tasks", "plan")


def differing(recorded: dict, manifest: dict) -> list:
    """The keys whose values differ between two manifests (the user's options first)."""
    keys = [k for k in set(recorded) | set(manifest) if k not in UNCOMPARED and recorded.get(k) != manifest.get(k)]
    rank = {k: i for i, k in enumerate(_ORDER)}
    return sorted(keys, key=lambda k: (rank.get(k, len(_ORDER)), k))


class Journal:
    """The journal of the run writing ``out``; ``get``/``put`` per task index (the hook of ``map_chunks``).

    ``Journal(out, resume=...)`` checks at once, before any work, that a
    journal found beside ``out`` may be used (``resume``); :meth:`open`
    then records or compares the manifest.
    """

    def __init__(self, out, *, resume: bool, command: str = "qmsr-oracle", version: str | None = None):
        self.out = pathlib.Path(out)
        self.version = version
        self.path = journal_path(self.out)
        self.resume = bool(resume)
        self.command = command
        self.manifest = None
        self._done: set[str] = set()
        self._parts = 0
        # one writer per output: taken before the journal is looked at, released by remove() (or at exit)
        self.lock = lock_output(self.out, command=command, notice=False)
        if self.path.exists() and not self.resume:
            self.lock.release()
            raise JournalError(f"{self.path} holds the journal of an unfinished run writing {self.out}: pass "
                               f"--resume to continue it, or remove {self.path} to start over")

    # -- set-up

    def open(self, manifest: dict) -> "Journal":
        """Start the journal with ``manifest``, or check that the existing one records the same (``--resume``)."""
        extra = {"journal_version": JOURNAL_VERSION}
        if self.version is not None:  # the tool's version: a resumed run is computed by the same code
            extra["version"] = self.version
        manifest = _canonical(dict(manifest, **extra))
        self.manifest = manifest
        mfile = self.path / "manifest.json"
        if self not in _OPEN:
            _OPEN.append(self)
        written = dict(manifest, writer_pid=os.getpid())  # who writes now (never compared on --resume)
        if self.path.exists():
            try:
                recorded = json.loads(mfile.read_text())
            except (OSError, ValueError):
                recorded = None
            if recorded is None:
                raise JournalError(f"`--resume`: {self.path} has no readable manifest.json; remove {self.path} "
                                   "to start over")
            differs = differing(recorded, manifest)
            if differs:
                key = differs[0]
                raise JournalError(f"`--resume`: the journal {self.path} belongs to another run: it was written with "
                                   f"{option_name(key)} {_show(recorded.get(key))}, this run has "
                                   f"{option_name(key)} {_show(manifest.get(key))}; rerun with the same inputs and "
                                   f"options, or remove {self.path} to start over")
            self.lock.say_takeover()  # a killed writer's lock, taken now that the run may go on
            try:  # the resumed run is the writer now
                self._write_atomic(mfile, (json.dumps(written, indent=1, sort_keys=True) + "\n").encode())
            except OSError as exc:
                raise OutputError(f"journal {self.path}: cannot update its manifest ({os_error_reason(exc)})") from None
            self._done = {p.name for p in self.path.iterdir() if p.name.endswith((".npz", ".json")) and not p.name.startswith(".")}
            total = manifest.get("n_tasks")
            n_chunks = sum(name.startswith("chunk-") for name in self._done)
            print(f"{self.command}: resuming from {self.path} ({n_chunks}"
                  + (f" of {total}" if total is not None else "") + " chunks done)", file=sys.stderr)
            return self
        self.lock.say_takeover()
        if self.resume:
            print(f"{self.command}: no journal at {self.path}; starting afresh", file=sys.stderr)
        try:
            self.path.mkdir()
            self._write_atomic(mfile, (json.dumps(written, indent=1, sort_keys=True) + "\n").encode())
        except OSError as exc:
            raise OutputError(f"journal {self.path}: cannot create it ({os_error_reason(exc)})") from None
        return self

    # -- the map_chunks hook

    prefix = "chunk"

    def _name(self, i: int) -> str:
        return f"{self.prefix}-{int(i):06d}.npz"

    def get(self, i: int):
        """The journalled result of task ``i``, or None (not done, or unreadable: it is run again)."""
        return self._get(self._name(i))

    def put(self, i: int, result) -> None:
        """Record the result of task ``i`` (whole or not at all)."""
        self._put(self._name(i), result, f"chunk {i}")

    def _get(self, name: str):
        if name not in self._done:
            return None
        try:
            with open(self.path / name, "rb") as fh:
                return decode_result(fh)
        except (OSError, EOFError, ValueError, KeyError):
            return None

    def _put(self, name: str, result, what: str) -> None:
        try:
            self._write_atomic(self.path / name, encode_result(result))
        except OSError as exc:
            raise OutputError(f"journal {self.path}: cannot write {what} ({os_error_reason(exc)}); the chunks written "
                              "so far are kept: rerun the same command with --resume") from None
        self._done.add(name)

    def next_part(self) -> "JournalPart":
        """The journal of the next chunked step of a run made of many (an analysis: one per solve, in order)."""
        self._parts += 1
        return JournalPart(self, self._parts - 1)

    def partial(self, n: int = 0) -> pathlib.Path:
        """Where the run's ``n``-th streamed output is written until it is complete (inside the journal)."""
        return self.path / f".partial-{int(n)}.h5"

    def n_chunks(self) -> int:
        """How many chunk files the journal holds now."""
        try:
            return sum(1 for p in self.path.iterdir() if p.name.startswith("chunk-") and p.name.endswith(".npz"))
        except OSError:
            return 0

    @property
    def n_done(self) -> int:
        return len(self._done)

    def remove(self) -> None:
        """Delete the journal (after the output is complete)."""
        shutil.rmtree(self.path, ignore_errors=True)
        if self in _OPEN:
            _OPEN.remove(self)
        self.release()

    def release(self) -> None:
        """Let another writer have the output (the journal, if any, stays)."""
        if self.lock is not None:
            self.lock.release()

    @staticmethod
    def _write_atomic(path: pathlib.Path, data: bytes) -> None:
        tmp = path.with_name(f".{path.name}.tmp")
        try:
            with open(tmp, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise


class JournalPart:
    """Step ``n`` of a journalled run made of many chunked steps (the ``map_chunks`` hook for that step).

    An analysis solves many subsets one after the other, always in the same
    order for the same inputs; step ``n`` keeps its chunks as
    ``chunk-NNNN-IIIIII.npz`` and its own manifest (``part-NNNN.json``), which
    ``--resume`` checks like the run's.
    """

    def __init__(self, journal: Journal, n: int):
        self.journal, self.n = journal, int(n)

    def _name(self, i: int) -> str:
        return f"chunk-{self.n:04d}-{int(i):06d}.npz"

    def open(self, manifest: dict) -> "JournalPart":
        j = self.journal
        manifest = _canonical(manifest)
        name = f"part-{self.n:04d}.json"
        if name in j._done:
            try:
                recorded = json.loads((j.path / name).read_text())
            except (OSError, ValueError):
                recorded = None
            if recorded != manifest:
                raise JournalError(f"`--resume`: step {self.n} of the journal {j.path} belongs to another run; "
                                   f"remove {j.path} to start over")
            return self
        try:
            j._write_atomic(j.path / name, json.dumps(manifest, sort_keys=True).encode())
        except OSError as exc:
            raise OutputError(f"journal {j.path}: cannot write {name} ({os_error_reason(exc)}); the chunks written "
                              "so far are kept: rerun the same command with --resume") from None
        j._done.add(name)
        return self

    def get(self, i: int):
        return self.journal._get(self._name(i))

    def put(self, i: int, result) -> None:
        self.journal._put(self._name(i), result, f"chunk {i} of step {self.n}")


def kept_on_exit() -> list:
    """The journals an interrupted command leaves, as ``(path, chunks, total or None)``; those without a chunk removed.

    Called once the command stops (Ctrl-C): a journal holding no chunk
    could only make ``--resume`` necessary for nothing, so it goes.
    """
    kept = []
    for j in list(_OPEN):
        n = j.n_chunks()
        if n == 0:
            j.remove()
            continue
        # an analysis (many chunked steps) does not know its total number of chunks in advance
        total = j.manifest.get("n_tasks") if j.manifest is not None and not j._parts else None
        kept.append((j.path, n, total))
    return kept


def forget_open() -> None:
    """Forget the journals opened so far (the command is over: the next one in this process starts clean)."""
    _OPEN.clear()
