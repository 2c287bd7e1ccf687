"""Compute the next item of an iterator in a background thread while the current one is used.

The simulated links write one session chunk in real time and then compute the
next: done inline, a 7 s chunk at 100 Hz held the byte stream up for about
70 ms at every chunk boundary, and the samples then arrived as one burst.
"""
from __future__ import annotations

import queue
import threading
from typing import Iterable, Iterator, TypeVar

T = TypeVar('T')
_END = object()


def prefetched(items: Iterable[T], depth: int = 1, name: str = 'prefetch') -> Iterator[T]:
    """Yield ``items`` in order, computing up to ``depth`` ahead in a daemon thread.

    An exception raised by ``items`` is raised here, at its place in the order.
    """
    q: queue.Queue = queue.Queue(maxsize=max(1, int(depth)))
    stop = threading.Event()

    def put(entry: tuple) -> bool:
        """Wait for room, or give up once the consumer has stopped."""
        while not stop.is_set():
            try:
                q.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put((item, None)):
                    return
            put((_END, None))
        except BaseException as exc:  # handed to the consumer
            put((_END, exc))

    worker = threading.Thread(target=produce, name=name, daemon=True)
    worker.start()
    try:
        while True:
            item, exc = q.get()
            if item is _END:
                if exc is not None:
                    raise exc
                return
            yield item
    finally:
        stop.set()
