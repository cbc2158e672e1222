"""Per-cycle records on disk as the run goes: one ``.npy`` file per column.

A process keeps its per-cycle record in plain lists (cheap to append in the
loop) and hands them to a :class:`RecordWriter` every few thousand cycles,
which appends them to one ``.npy`` file per column and empties the lists. So
memory stays flat however long the run, and the end of a run only writes the
last chunk and the files' headers.

In a real-time process the writer is deferred (``RecordWriter(path,
deferred=True)``): a spill only hands over copies of the lists, and the loop
calls :meth:`RecordWriter.work` once a cycle, in the time it has to spare, to
convert and write one piece of :data:`PIECE_ROWS` rows. A spill then never
stalls a cycle by the milliseconds a whole chunk's conversion takes. (A writer
thread would not do: it takes the interpreter lock from the loop while the loop
computes, not only while it waits.)

A record is a directory::

    drive.rec/
        time_s.npy  theta_m.npy  ...   per-cycle columns (1-D, or 2-D for bytes)
        meta.json                      counters and settings (small)

It is written as ``<name>.part/`` and renamed when complete: a record is whole
or absent, never half-written (a full disk removes the partial directory).
:func:`load_record` opens the columns memory-mapped, so reading a long run's
record costs no more memory than the columns actually touched.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np

from protocols.errors import HilBenchError

__all__ = ["Record", "RecordError", "RecordWriter", "load_record", "peak_rss_mib"]

#: Rows a process keeps in its lists before they go to disk.
SPILL_ROWS = 2048

#: Rows a deferred writer converts at a time: tens of microseconds, not the
#: milliseconds of a whole chunk.
PIECE_ROWS = 256

_MAGIC = b"\x93NUMPY\x01\x00"
#: Fixed length of the header we write (magic + length + dict, padded): room for
#: any shape, so the header is rewritten in place once the row count is known.
_HEADER_LEN = 128
_META = "meta.json"
#: Columns smaller than this are read into memory instead of mapped.
_MAP_BYTES = 1 << 20


class RecordError(HilBenchError, OSError):
    """A record could not be written (disk full, file too large, ...); names the file."""


def _header(dtype: np.dtype[Any], shape: tuple[int, ...]) -> bytes:
    text = repr({"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                 "shape": shape})
    room = _HEADER_LEN - len(_MAGIC) - 2
    body = text.encode("latin1").ljust(room - 1) + b"\n"
    if len(body) != room:
        raise ValueError(f"npy header too long for {dtype} {shape}")
    return _MAGIC + len(body).to_bytes(2, "little") + body


class _Column:
    """One ``.npy`` file that grows along its first axis."""

    def __init__(self, path: Path, first: np.ndarray) -> None:
        self.path = path
        self.dtype = first.dtype
        self.tail = first.shape[1:]
        self.rows = 0
        self.file: IO[bytes] = open(path, "wb")  # noqa: SIM115 - closed by finish()
        self.file.write(_header(self.dtype, (0, *self.tail)))

    def append(self, a: np.ndarray) -> None:
        if a.shape[1:] != self.tail:
            raise ValueError(f"{self.path.name}: rows of shape {a.shape[1:]}, not {self.tail}")
        self.file.write(np.ascontiguousarray(a, dtype=self.dtype).tobytes())
        self.rows += len(a)

    def finish(self) -> None:
        self.file.seek(0)
        self.file.write(_header(self.dtype, (self.rows, *self.tail)))
        self.file.close()


#: Chunks a deferred writer holds at most before it writes them all at once.
_MAX_JOBS = 256


class _Job:
    """A chunk a deferred writer has yet to write: the rows of one column (``name``),
    or rows that ``make`` turns into columns; ``pos`` rows are done."""

    __slots__ = ("fresh", "make", "name", "pos", "rows")

    def __init__(self, rows: Any, name: str = "",
                 make: Callable[[Any], Mapping[str, Any]] | None = None) -> None:
        self.rows = rows
        self.name = name
        self.make = make
        self.pos = 0
        self.fresh: dict[str, list[np.ndarray]] = {}


class RecordWriter:
    """Writes a record directory column by column, chunk by chunk.

    Parameters
    ----------
    path : the record directory to create (replaced if it exists)
    deferred : hold what is appended until :meth:`work` writes it piece by piece
        (a real-time loop); :meth:`close` writes the rest

    Every method raises :class:`RecordError` when the disk refuses a write; the
    partial directory is then removed (:meth:`abort`) and nothing is left.
    """

    def __init__(self, path: Path, deferred: bool = False) -> None:
        self.path = Path(path)
        self.part = self.path.with_name(self.path.name + ".part")
        self._columns: dict[str, _Column] = {}
        self._dtypes: dict[str, np.dtype[Any]] = {}
        self.deferred = deferred
        self._jobs: deque[_Job] = deque()
        try:
            shutil.rmtree(self.part, ignore_errors=True)
            self.part.mkdir(parents=False)
        except OSError as err:
            raise self._error(err) from err

    def _error(self, err: OSError) -> RecordError:
        self.abort()
        return RecordError(err.errno, f"{err.strerror or err} ({self.path})")

    def declare(self, name: str, dtype: Any) -> None:
        """Fix the dtype of a column before its first rows (else it follows them)."""
        self._dtypes[name] = np.dtype(dtype)

    def append(self, columns: Mapping[str, Any]) -> None:
        """Append rows: column name -> sequence of rows (every column may differ in length).

        A deferred writer keeps the sequences until :meth:`work` has written them:
        hand over copies (as :func:`take` does), never lists that go on growing.
        """
        if not self.deferred:
            self._write(columns)
            return
        for name, rows in columns.items():
            if len(rows):
                self._defer(_Job(rows, name=name))

    def append_rows(self, make: Callable[[Any], Mapping[str, Any]], rows: Any) -> None:
        """Append the columns ``make(rows)`` returns; a deferred writer calls ``make`` on
        :data:`PIECE_ROWS` rows at a time from :meth:`work`, so building the columns
        (e.g. from logged frames) costs the loop no more than a piece at once."""
        if not self.deferred:
            self._write(make(rows))
        elif len(rows):
            self._defer(_Job(rows, make=make))

    def _defer(self, job: _Job) -> None:
        if len(self._jobs) >= _MAX_JOBS:  # a loop that never has time: bound the memory
            self.flush()
        self._jobs.append(job)

    def _write(self, columns: Mapping[str, Any]) -> None:
        try:
            for name, rows in columns.items():
                if len(rows):
                    self._put(name, np.asarray(rows, dtype=self._dtypes.get(name)))
        except OSError as err:
            raise self._error(err) from err

    def _column_dtype(self, name: str) -> np.dtype[Any] | None:
        col = self._columns.get(name)
        return col.dtype if col is not None else self._dtypes.get(name)

    def _put(self, name: str, a: np.ndarray) -> None:
        col = self._columns.get(name)
        if col is None:
            col = self._columns[name] = _Column(self.part / f"{name}.npy", a)
        col.append(a)

    def work(self) -> bool:
        """Write one piece (:data:`PIECE_ROWS` rows of one column) of what a deferred
        writer holds; True while more is left. A real-time loop calls it once a cycle,
        where it has time to spare."""
        if not self._jobs:
            return False
        job = self._jobs[0]
        piece = job.rows[job.pos:job.pos + PIECE_ROWS]
        job.pos += PIECE_ROWS
        done = job.pos >= len(job.rows)
        try:
            columns = {job.name: piece} if job.make is None else job.make(piece)
            for name, rows in columns.items():
                if not len(rows):
                    continue
                a = np.asarray(rows, dtype=self._column_dtype(name))
                if name in self._columns:
                    self._columns[name].append(a)
                else:
                    # A new column takes the dtype the whole chunk at once would have.
                    job.fresh.setdefault(name, []).append(a)
            if done:
                self._jobs.popleft()
                for name, parts in job.fresh.items():
                    dtype = np.result_type(*parts)
                    for part in parts:
                        self._put(name, part.astype(dtype, copy=False))
        except OSError as err:
            raise self._error(err) from err
        return bool(self._jobs)

    def flush(self) -> None:
        """Write everything a deferred writer still holds."""
        while self.work():
            pass

    def close(self, meta: Mapping[str, Any], empty: Mapping[str, tuple[Any, tuple[int, ...]]]
              | None = None) -> None:
        """Finish every column, write ``meta`` (JSON) and make the record visible.

        ``empty`` gives dtype and row shape of columns that may have had no rows,
        so that a short record has the same columns as a long one.
        """
        self.flush()
        try:
            for name, (dtype, tail) in (empty or {}).items():
                if name not in self._columns:
                    self._columns[name] = _Column(self.part / f"{name}.npy",
                                                  np.zeros((0, *tail), dtype=dtype))
            for col in self._columns.values():
                col.finish()
            (self.part / _META).write_text(json.dumps(meta))
            if self.path.is_dir():
                shutil.rmtree(self.path)
            elif self.path.exists():
                self.path.unlink()
            os.replace(self.part, self.path)
        except OSError as err:
            raise self._error(err) from err

    def abort(self) -> None:
        """Remove what was written (and what a deferred writer still holds)."""
        self._jobs.clear()
        for col in self._columns.values():
            with contextlib.suppress(OSError):
                col.file.close()
        self._columns.clear()
        shutil.rmtree(self.part, ignore_errors=True)


class Record(Mapping[str, np.ndarray]):
    """A record read back: column name -> array (memory-mapped when large).

    ``meta`` is the record's ``meta.json``; its entries are also items, as 0-d
    arrays (scalars) or arrays, so ``rec["enable_cycle"]`` works like a column.
    Usable as a context manager, like ``np.load`` of an ``.npz``.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        meta = self.path / _META
        if not meta.is_file():
            raise FileNotFoundError(f"{self.path} is not a complete record (no {_META})")
        self.meta: dict[str, Any] = json.loads(meta.read_text())
        self._files = {p.stem: p for p in sorted(self.path.glob("*.npy"))}

    @property
    def files(self) -> list[str]:
        """Every item's name (the columns, then the meta entries)."""
        return [*self._files, *(k for k in self.meta if k not in self._files)]

    def __getitem__(self, name: str) -> np.ndarray:
        path = self._files.get(name)
        if path is None:
            if name in self.meta:
                return np.asarray(self.meta[name])
            raise KeyError(name)
        big = path.stat().st_size >= _MAP_BYTES
        return np.load(path, mmap_mode="r" if big else None)

    def __iter__(self) -> Iterator[str]:
        return iter(self.files)

    def __len__(self) -> int:
        return len(self.files)

    def __enter__(self) -> Record:
        return self

    def __exit__(self, kind: type[BaseException] | None, err: BaseException | None,
                 tb: TracebackType | None) -> None:
        return None


def peak_rss_mib() -> float:
    """This process's peak resident set size so far (MiB), as the kernel counts it."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def load_record(path: Path | str) -> Record:
    """Open a record directory written by :class:`RecordWriter`."""
    return Record(Path(path))


def take(writer: RecordWriter, lists: Mapping[str, list[Any]], release: Any = None) -> None:
    """Move every row of ``lists`` to ``writer`` and empty them.

    ``release`` (optional) is called after the rows are written and before the
    lists are emptied: a telemetry tap hands over what it has not yet and drops
    the rows it holds (it may shorten the same lists; rows are never lost or
    written twice, as nothing appends in between).
    """
    before = {name: len(lst) for name, lst in lists.items()}
    writer.append({name: lst[:before[name]] for name, lst in lists.items()})
    if release is not None:
        release()
    for lst in lists.values():
        lst.clear()  # every row left is one just written

