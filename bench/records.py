"""Per-cycle records on disk as the run goes: one ``.npy`` file per column.

A process keeps its per-cycle record in plain lists (cheap to append in the
loop) and hands them to a :class:`RecordWriter` every few thousand cycles,
which appends them to one ``.npy`` file per column and empties the lists. So
memory stays flat however long the run, and the end of a run only writes the
last chunk and the files' headers.

In a real-time process the writer works in the background
(``RecordWriter(path, background=True)``): the loop thread only hands over
copies of the lists, and a thread of the writer converts them into arrays in
pieces of :data:`PIECE_ROWS` rows and writes them, so a spill never stalls a
cycle by the milliseconds a whole chunk's conversion takes (the interpreter
lock changes hands between pieces; see :func:`bench.rtsched.apply`).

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
import queue
import shutil
import threading
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np

from protocols.errors import HilBenchError

__all__ = ["Record", "RecordError", "RecordWriter", "load_record", "peak_rss_mib"]

#: Rows a process keeps in its lists before they go to disk.
SPILL_ROWS = 2048

#: Rows a background writer converts at a time: each piece holds the interpreter
#: lock for tens of microseconds, not the milliseconds of a whole chunk.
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


class RecordWriter:
    """Writes a record directory column by column, chunk by chunk.

    Parameters
    ----------
    path : the record directory to create (replaced if it exists)

    Every method raises :class:`RecordError` when the disk refuses a write; the
    partial directory is then removed (:meth:`abort`) and nothing is left.
    """

    def __init__(self, path: Path, background: bool = False) -> None:
        self.path = Path(path)
        self.part = self.path.with_name(self.path.name + ".part")
        self._columns: dict[str, _Column] = {}
        self._dtypes: dict[str, np.dtype[Any]] = {}
        self._queue: queue.SimpleQueue[tuple[Callable[..., Any], tuple[Any, ...]] | None] | None
        self._queue = None
        self._thread: threading.Thread | None = None
        self._failed: RecordError | None = None
        try:
            shutil.rmtree(self.part, ignore_errors=True)
            self.part.mkdir(parents=False)
        except OSError as err:
            raise self._error(err) from err
        if background:
            self._queue = queue.SimpleQueue()
            self._thread = threading.Thread(target=self._work, name=f"record {self.path.name}",
                                            daemon=True)
            self._thread.start()

    def _error(self, err: OSError) -> RecordError:
        self.abort()
        return RecordError(err.errno, f"{err.strerror or err} ({self.path})")

    def declare(self, name: str, dtype: Any) -> None:
        """Fix the dtype of a column before its first rows (else it follows them)."""
        self._dtypes[name] = np.dtype(dtype)

    def append(self, columns: Mapping[str, Any]) -> None:
        """Append rows: column name -> sequence of rows (every column may differ in length).

        A background writer keeps ``columns`` as given until it has written them:
        hand over copies (as :func:`take` does), never lists that go on growing.
        """
        self.append_from(dict, columns)

    def append_from(self, make: Callable[..., Mapping[str, Any]], *args: Any) -> None:
        """Append the rows ``make(*args)`` returns (column name -> rows); a background
        writer calls ``make`` in its own thread, so building the columns costs the
        caller nothing."""
        if self._failed is not None:
            raise self._failed
        if self._queue is not None:
            self._queue.put((make, args))
            return
        self._append(make(*args), pieces=False)

    def _append(self, columns: Mapping[str, Any], pieces: bool) -> None:
        try:
            for name, rows in columns.items():
                n = len(rows)
                if not n:
                    continue
                col = self._columns.get(name)
                if not pieces:
                    a = np.asarray(rows, dtype=self._dtypes.get(name))
                    if col is None:
                        col = self._columns[name] = _Column(self.part / f"{name}.npy", a)
                    col.append(a)
                    continue
                dtype = col.dtype if col is not None else self._dtypes.get(name)
                parts = [np.asarray(rows[i:i + PIECE_ROWS], dtype=dtype)
                         for i in range(0, n, PIECE_ROWS)]
                if col is None:
                    # The dtype the whole chunk at once would have had.
                    first = parts[0].astype(np.result_type(*parts), copy=False)
                    col = self._columns[name] = _Column(self.part / f"{name}.npy", first)
                for a in parts:
                    col.append(a)
        except OSError as err:
            raise self._error(err) from err

    def _work(self) -> None:
        assert self._queue is not None
        while (item := self._queue.get()) is not None:
            if self._failed is not None:
                continue  # the record is gone; what comes is dropped
            make, args = item
            try:
                self._append(make(*args), pieces=True)
            except RecordError as err:
                self._failed = err
            except OSError as err:
                self._failed = self._error(err)
            except Exception as err:  # reported to the owner, never lost
                self.abort()
                self._failed = RecordError(0, f"cannot write {self.path}: {err!r}")

    def flush(self) -> None:
        """Wait until a background writer has written everything handed over; raise
        what it met."""
        if self._thread is not None and self._queue is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None
            self._queue = None
        if self._failed is not None:
            raise self._failed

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
        """Remove what was written (a background writer drops what it still holds)."""
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            if self._failed is None:
                self._failed = RecordError(0, f"record {self.path} aborted")
            assert self._queue is not None
            self._queue.put(None)
            thread.join()
            self._thread = self._queue = None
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

