"""Reading and writing beside the work: a batch iterator read ahead on a thread, a sink
written behind on another.

pyarrow reads and writes Parquet without the GIL, and the solvers' kernels release it
too, so a long log's reading, solving and writing overlap on the cores there are.  At
most ``depth`` batches wait in each queue: memory stays bounded.  An exception on either
thread is raised again in the caller's, at the next batch or at close.
"""

from __future__ import annotations

import queue
import threading

__all__ = ["read_ahead", "WriteBehind"]

_END = object()


def read_ahead(batches, depth=2):
    """Yield the items of ``batches``, read up to ``depth`` ahead on a thread."""
    q = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def fill():
        try:
            for item in batches:
                while not stop.is_set():
                    try:
                        q.put((item, None), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put((_END, None))
        except BaseException as exc:  # noqa: BLE001 - raised again in the consumer
            q.put((_END, exc))

    worker = threading.Thread(target=fill, name="magpipe-read-ahead", daemon=True)
    worker.start()
    try:
        while True:
            item, exc = q.get()
            if exc is not None:
                raise exc
            if item is _END:
                return
            yield item
    finally:
        stop.set()
        worker.join()


class WriteBehind:
    """``sink(item)`` called on a thread, in order, with up to ``depth`` items waiting.

    Use as a context manager; leaving it waits for the writes (and raises a write's
    exception), or on an exception in the block drops what is still queued.
    """

    def __init__(self, sink, depth=2):
        self.sink = sink
        self.q = queue.Queue(maxsize=depth)
        self.error = None
        self.worker = threading.Thread(target=self._drain, name="magpipe-write-behind", daemon=True)
        self.worker.start()

    def _drain(self):
        while True:
            item = self.q.get()
            if item is _END:
                return
            if self.error is None:
                try:
                    self.sink(item)
                except BaseException as exc:  # noqa: BLE001 - raised again in the caller
                    self.error = exc

    def __call__(self, item):
        if self.error is not None:
            raise self.error
        self.q.put(item)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.error = self.error or exc
        self.q.put(_END)
        self.worker.join()
        if exc_type is None and self.error is not None:
            raise self.error
        return False
