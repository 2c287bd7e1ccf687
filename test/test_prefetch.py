"""links.prefetch: the next item is computed while the current one is used; order
and errors are kept."""
import time

import pytest

from wimu_ros.links.prefetch import prefetched


def test_order_and_work_ahead():
    made = []

    def items():
        for k in range(4):
            made.append(k)
            yield k

    it = prefetched(items())
    assert next(it) == 0
    # while the consumer holds item 0, item 1 is made in the background (it waits for
    # room after that: depth 1); polled, with no timing assertion
    deadline = time.monotonic() + 10
    while len(made) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert made[:2] == [0, 1]
    assert list(it) == [1, 2, 3]


def test_error_is_raised_in_its_place():
    def items():
        yield 'a'
        raise ValueError('chunk 2 failed')

    it = prefetched(items())
    assert next(it) == 'a'
    with pytest.raises(ValueError, match='chunk 2 failed'):
        next(it)
