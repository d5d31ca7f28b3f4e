"""The decoder thread: frames arrive in order, its errors reach the caller, and it stops when the
map stops early."""

from __future__ import annotations

import threading
import time

import pytest

from reeffield.errors import InputError
from reeffield.video import prefetch


def test_prefetch_keeps_order_and_ends():
    assert list(prefetch(iter(range(100)), depth=3)) == list(range(100))


def test_prefetch_raises_the_producers_error_after_its_items():
    def items():
        yield 1
        yield 2
        raise InputError("video ends mid-frame", "re-copy the file")

    got = []
    with pytest.raises(InputError, match="mid-frame"):
        for x in prefetch(items()):
            got.append(x)
    assert got == [1, 2]


def test_closing_stops_the_producer_and_closes_its_source():
    produced, closed = [], threading.Event()

    def items():
        try:
            for k in range(10_000):
                produced.append(k)
                yield k
        finally:
            closed.set()

    it = prefetch(items(), depth=2)
    assert next(it) == 0
    it.close()
    assert closed.wait(5)
    n = len(produced)
    time.sleep(0.2)
    assert len(produced) == n < 10  # bounded read-ahead, and nothing after the close
