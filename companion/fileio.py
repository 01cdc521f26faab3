"""Files that must never be seen half-written (metrics, statistics), and logs written as
they go without blocking a control loop."""

from __future__ import annotations

import os
import queue
import tempfile
import threading
from pathlib import Path


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder, fsync, then
    ``os.replace``: a reader sees the old file or the new one, never a torn one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class AppendLog:
    """Append-only log file written by a background thread, as PX4's logger writes from its
    own thread: a control loop never blocks on the disk (a write into a page cache full of
    dirty pages can sleep for tens of ms).

    :meth:`write` buffers; :meth:`flush` hands what was written since to the thread as one
    chunk, which it writes with one ``os.write`` (no user-space buffer): a reader sees whole
    chunks, and a process killed at any moment loses only the chunks still queued (the last
    milliseconds). A write error in the thread stops the log and is raised by the next
    :meth:`flush` or :meth:`close`. ``head`` (e.g. a CSV header) is written before the
    constructor returns. ``background=False``: written in the caller's thread.
    """

    def __init__(self, path: str | os.PathLike[str], *, background: bool = True,
                 head: bytes = b"") -> None:
        self.path = Path(path)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._buf: list[bytes] = []
        self._error: OSError | None = None
        try:
            self._write_all(head)  # at once: a reader never sees the file without its header
        except OSError:
            os.close(self._fd)
            raise
        self._queue: queue.SimpleQueue[bytes | None] | None = None
        self._thread: threading.Thread | None = None
        if background:
            self._queue = queue.SimpleQueue()
            self._thread = threading.Thread(target=self._drain, name=f"log {self.path.name}",
                                            daemon=True)
            self._thread.start()

    def write(self, data: bytes) -> None:
        self._buf.append(data)

    def flush(self) -> None:
        if self._error is not None:
            raise self._error
        if not self._buf or self._fd < 0:
            return
        chunk = b"".join(self._buf)
        self._buf.clear()
        if self._queue is not None:
            self._queue.put(chunk)
        else:
            self._write_all(chunk)

    def close(self) -> None:
        """Flush, wait for the thread to write everything, close the file."""
        if self._fd < 0:
            return
        try:
            self.flush()
        finally:
            if self._queue is not None and self._thread is not None:
                self._queue.put(None)
                self._thread.join()
            os.close(self._fd)
            self._fd = -1
        if self._error is not None:
            raise self._error

    def _write_all(self, chunk: bytes) -> None:
        view = memoryview(chunk)
        while view:
            view = view[os.write(self._fd, view):]

    def _drain(self) -> None:
        assert self._queue is not None
        while (chunk := self._queue.get()) is not None:
            if self._error is None:
                try:
                    self._write_all(chunk)
                except OSError as exc:  # disk full, I/O error: stop logging, tell the owner
                    self._error = exc
