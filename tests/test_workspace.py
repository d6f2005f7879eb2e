"""Workspace buffers: reused while they hold a request, grown (and let go) when they do not."""

import numpy as np

from slam_ogm.core.workspace import Workspace


def test_a_request_that_fits_is_the_same_memory_and_a_bigger_one_a_new_buffer():
    ws = Workspace()
    a = ws.empty("x", 100, np.float32)
    a[:] = 7.0
    b = ws.empty("x", 60, np.float32)
    assert b.shape == (60,) and np.shares_memory(a, b) and (b == 7.0).all()  # whatever it held
    c = ws.empty("x", 1000, np.float32)
    assert not np.shares_memory(a, c) and (a == 7.0).all()  # the old view stays valid
    assert np.shares_memory(ws.empty("x", 900, np.float32), c)
    assert not np.shares_memory(ws.empty("x", 10, np.int64), c)  # another dtype: another buffer
    assert ws.empty("seg", (5, 7), np.float64).shape == (5, 7)
    assert (ws.zeros("x", 10, np.int64) == 0).all()


def test_reserved_room_is_what_the_next_requests_get():
    ws = Workspace()
    ws.reserve("x", 1000, np.uint16)
    held = ws.empty("x", 1, np.uint16)
    before = ws.nbytes
    for n in (10, 500, 1000):
        assert np.shares_memory(ws.empty("x", n, np.uint16), held)
    ws.reserve("x", 800, np.uint16)  # less than it holds: nothing changes
    assert np.shares_memory(ws.empty("x", 1000, np.uint16), held) and ws.nbytes == before >= 2000
    ws.release()
    assert ws.nbytes == 0
