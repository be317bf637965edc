"""A disk that fills up on demand, for tests/reliability/test_disk_full.py.

Python's ``open`` (``builtins.open`` and ``io.open``, which pathlib, zipfile, pickle, json
and numpy go through) is replaced so that files opened for writing under ``root`` live
on a fake disk: once it is full, their raw writes fail with ``OSError(ENOSPC)``
part-way, under Python's own buffered and text layers, the way a real full filesystem
fails a ``write``. The disk fills when a chosen file is opened for writing
(``fill_when``, after ``room`` more bytes) and is given back by ``free()``.
Imported by the test and, by path, by the worker subprocess it starts.
"""

from __future__ import annotations

import builtins
import errno
import io
import os
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

_real_open = io.open


class _RawFileOnFullDisk(io.RawIOBase):
    """The raw file under Python's buffered/text layers: where a full disk shows (ENOSPC)."""

    def __init__(self, raw: io.FileIO, disk: "FullDisk", path: Path) -> None:
        super().__init__()
        self._raw, self._disk, self._path = raw, disk, path

    @property
    def name(self) -> Any:
        return self._raw.name

    @property
    def mode(self) -> str:
        return self._raw.mode

    def write(self, data: Any) -> int:
        data = memoryview(data).cast("B")
        room = self._disk.take(len(data), self._path)
        if room < len(data):  # the disk fills up part-way through this write
            if room:
                self._raw.write(data[:room])
            # As from a real write(): errno and message, no file name.
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._raw.write(data)

    def readinto(self, buffer: Any) -> int:
        return self._raw.readinto(buffer)

    def readable(self) -> bool:
        return self._raw.readable()

    def writable(self) -> bool:
        return self._raw.writable()

    def seekable(self) -> bool:
        return self._raw.seekable()

    def seek(self, pos: int, whence: int = 0) -> int:
        return self._raw.seek(pos, whence)

    def tell(self) -> int:
        return self._raw.tell()

    def truncate(self, size: int | None = None) -> int:
        return self._raw.truncate(size)

    def fileno(self) -> int:
        return self._raw.fileno()

    def close(self) -> None:
        if not self.closed:
            try:
                super().close()
            finally:
                self._raw.close()


class FullDisk:
    """Files under ``root`` live on a disk that can fill up (see the module docstring)."""

    def __init__(self, root: Path, monkeypatch: Any = None) -> None:
        self.root = str(root.resolve())
        self._trigger: Callable[[Path], bool] | None = None
        self._room_after_trigger = 0
        self.room: int | None = None  # None: plenty of space
        self.failed: list[Path] = []
        self._lock = threading.Lock()
        for module in (builtins, io):  # undone by monkeypatch, or lasts for the process
            if monkeypatch is not None:
                monkeypatch.setattr(module, "open", self._open)
            else:
                module.open = self._open

    def fill_when(self, trigger: Callable[[Path], bool], room: int = 0) -> None:
        """The disk becomes full ``room`` bytes after a file matching ``trigger`` is opened to write."""
        with self._lock:
            self._trigger, self._room_after_trigger, self.room = trigger, room, None

    def free(self) -> None:
        """Space is back."""
        with self._lock:
            self._trigger, self.room = None, None

    def take(self, n: int, path: Path) -> int:
        """Claim ``n`` bytes; returns how many fit."""
        with self._lock:
            if self.room is None:
                return n
            got = min(n, self.room)
            self.room -= got
            if got < n:
                self.failed.append(path)
            return got

    def _open(self, file, mode="r", buffering=-1, encoding=None, errors=None, newline=None,  # type: ignore[no-untyped-def]
              closefd=True, opener=None):
        writing = any(c in mode for c in "wax+")
        if not writing or not isinstance(file, (str, os.PathLike)):
            return _real_open(file, mode, buffering, encoding, errors, newline, closefd, opener)
        path = Path(os.fspath(file)).resolve()
        if not str(path).startswith(self.root):
            return _real_open(file, mode, buffering, encoding, errors, newline, closefd, opener)
        with self._lock:
            if self._trigger is not None and self.room is None and self._trigger(path):
                self.room = self._room_after_trigger
        # The same layers as open(): raw file, buffered writer, text wrapper. Only the raw
        # writes are metered, so a full disk surfaces where it does for real: in a flush.
        raw = _RawFileOnFullDisk(io.FileIO(file, mode.replace("b", "").replace("t", ""), closefd, opener), self, path)
        if buffering == 0 and "b" in mode:
            return raw
        size = buffering if buffering > 1 else io.DEFAULT_BUFFER_SIZE
        buffered = io.BufferedRandom(raw, size) if "+" in mode else io.BufferedWriter(raw, size)
        if "b" in mode:
            return buffered
        return io.TextIOWrapper(buffered, encoding, errors, newline, line_buffering=buffering == 1)
