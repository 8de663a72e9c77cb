"""Frames decoded ahead on a second thread: same items, same order, errors where they happened."""

from __future__ import annotations

import threading

import pytest

from slam.io.prefetch import prefetched


def test_items_come_in_order_from_another_thread():
    threads = []

    def produce():
        for i in range(50):
            threads.append(threading.current_thread().name)
            yield i

    assert list(prefetched(produce(), depth=4)) == list(range(50))
    assert set(threads) == {"frame-reader"}
    assert list(prefetched(iter(range(5)), depth=0)) == [0, 1, 2, 3, 4]


def test_an_error_reaches_the_consumer_after_the_items_before_it():
    def produce():
        yield 1
        yield 2
        raise ValueError("frame 3 is corrupt")

    got = []
    with pytest.raises(ValueError, match="frame 3 is corrupt"):
        for item in prefetched(produce(), depth=8):
            got.append(item)
    assert got == [1, 2]


def test_stopping_early_stops_the_reader():
    produced = []

    def produce():
        for i in range(10_000):
            produced.append(i)
            yield i

    items = prefetched(produce(), depth=2)
    for item in items:
        if item == 3:
            break
    items.close()  # what the interpreter does when the loop's generator goes away
    # The reader ran at most the queue's depth (plus the item it was holding) past the consumer.
    assert len(produced) <= 3 + 1 + 2 + 1
    assert not any(t.name == "frame-reader" and t.is_alive() for t in threading.enumerate())
