"""Reading ahead and writing behind: order kept, memory bounded, errors raised in the caller."""

import threading

import pytest

from magpipe.io.prefetch import WriteBehind, read_ahead


def test_read_ahead_keeps_order_and_reads_at_most_depth_ahead():
    produced = []

    def batches():
        for i in range(10):
            produced.append(i)
            yield i

    it = read_ahead(batches(), depth=2)
    assert next(it) == 0
    threading.Event().wait(0.2)  # let the reader run ahead as far as it may
    assert len(produced) <= 1 + 2 + 1  # the one taken, two queued, one waiting to be put
    assert list(it) == list(range(1, 10))


def test_read_ahead_raises_the_readers_error_at_its_batch():
    def batches():
        yield 1
        raise ValueError("row 7: bad")

    it = read_ahead(batches())
    assert next(it) == 1
    with pytest.raises(ValueError, match="row 7"):
        next(it)


def test_write_behind_writes_in_order_and_raises_a_write_error():
    seen = []
    with WriteBehind(seen.append) as sink:
        for i in range(100):
            sink(i)
    assert seen == list(range(100))

    def fail(item):
        if item == 3:
            raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"), WriteBehind(fail) as sink:
        for i in range(10):
            sink(i)
