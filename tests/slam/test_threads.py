"""Channels, progress counts and workers of ``reconstruct`` (slam/threads.py): hand-overs in
order, blocking without polling, and a failure that wakes everyone."""

from __future__ import annotations

import threading
import time

import pytest

from directfusion.slam.threads import END, Channel, Progress, Worker


def test_channel_keeps_order_blocks_when_full_and_ends_after_draining():
    ch = Channel(2)
    assert ch.put(1) and ch.put(2)
    assert not ch.put(3, block=False)  # full
    got = []

    def consume():
        while (x := ch.get()) is not END:
            got.append(x)

    t = threading.Thread(target=consume)
    t.start()
    assert ch.put(3)  # blocks until the consumer made room
    ch.close()
    t.join(5)
    assert not t.is_alive() and got == [1, 2, 3]
    assert not ch.put(4)  # closed


def test_channel_abort_wakes_a_blocked_producer_and_consumer():
    full, empty = Channel(1), Channel(1)
    full.put("x")
    results = {}
    ts = [threading.Thread(target=lambda: results.setdefault("put", full.put("y"))),
          threading.Thread(target=lambda: results.setdefault("get", empty.get()))]
    for t in ts:
        t.start()
    time.sleep(0.05)
    full.abort()
    empty.abort()
    for t in ts:
        t.join(5)
    assert results == {"put": False, "get": END}


def test_put_latest_replaces_the_unconsumed_item():
    ch = Channel(1)
    assert ch.put_latest("a") is None
    assert ch.put_latest("b") == "a"  # dropped
    ch.close()
    assert ch.get() == "b" and ch.get() is END


def test_progress_waits_until_reached_or_finished():
    p = Progress()
    threading.Timer(0.05, p.advance, args=(3,)).start()
    assert p.wait_for(3) == 3
    threading.Timer(0.05, p.finish).start()
    assert p.wait_for(10) == 3  # finished: nothing more will come


def test_worker_runs_items_in_order_and_reports_its_failure():
    seen, errors = [], []
    w = Worker("w", seen.append, 4, errors.append)
    w.start()
    for i in range(10):
        assert w.submit(i)
    w.finish()
    assert seen == list(range(10)) and w.done.value == 10 and w.error is None and w.cpu_s >= 0

    def boom(item):
        raise ValueError(f"bad {item}")

    bad = Worker("bad", boom, 4, errors.append)
    bad.start()
    bad.submit(7)
    bad.finish()
    assert isinstance(bad.error, ValueError) and errors == [bad.error]
    assert bad.done.wait_for(100) == 0  # finished: a waiter is not left hanging


def test_dropped_items_count_as_done():
    gate = threading.Event()
    w = Worker("slow", lambda item: gate.wait(5), 1, lambda e: None)
    w.start()
    w.submit(0)
    time.sleep(0.05)  # the worker holds item 0
    assert w.submit(1)  # queued
    assert not w.submit(2, block=False)  # full: dropped, counted as done
    gate.set()
    w.finish()
    assert w.done.value == 3 and w.items == 2


def test_channel_rejects_no_capacity():
    with pytest.raises(ValueError):
        Channel(0)
