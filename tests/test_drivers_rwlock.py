"""The Harvester's read-write lock: readers share it, a writer waits for them and is
preferred over readers that come after it."""

from __future__ import annotations

import threading
import time

from drivers.rwlock import ReadWriteLock

WAIT_S = 10.0


def test_readers_share_and_a_waiting_writer_goes_before_later_readers() -> None:
    lock = ReadWriteLock()
    order: list[str] = []
    first_in, release_first = threading.Event(), threading.Event()
    writer_in = threading.Event()

    def first_reader() -> None:
        with lock.shared():
            first_in.set()
            release_first.wait(WAIT_S)
            order.append("reader 1 out")

    def writer() -> None:
        with lock.exclusive():
            order.append("writer")
            writer_in.set()

    def later_reader() -> None:
        with lock.shared():
            order.append("reader 2")

    threads = [threading.Thread(target=first_reader)]
    threads[0].start()
    assert first_in.wait(WAIT_S)
    with lock.shared():  # a second reader gets in beside the first
        order.append("shared beside reader 1")
    threads.append(threading.Thread(target=writer))
    threads[1].start()
    deadline = time.monotonic() + WAIT_S
    while not lock._writers_waiting:  # noqa: SLF001  # the writer is queued
        assert time.monotonic() < deadline, "the writer never queued"
        time.sleep(0.01)
    threads.append(threading.Thread(target=later_reader))
    threads[2].start()
    release_first.set()
    for thread in threads:
        thread.join(WAIT_S)
        assert not thread.is_alive()
    assert order == ["shared beside reader 1", "reader 1 out", "writer", "reader 2"]
