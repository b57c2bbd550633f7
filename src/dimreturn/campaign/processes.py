"""One pool of worker processes and one way of stopping them, for everything that runs work apart.

A sweep trains each run (:mod:`dimreturn.campaign.sweep`) and the cost model times each probe
(:mod:`dimreturn.campaign.costs`) in a process of its own: a fresh spawned process per item, so that JAX's
state (its compiled programs, its memory) never leaks from one to the next, and so that a run
that dies (killed, out of memory) fails only itself. :func:`spawned` is that pool;
:func:`signals_raise` turns SIGINT and SIGTERM into an exception, so that the ``finally`` of
whoever started workers stops them before the command exits (by default SIGTERM ends a process
at once and its workers run on, adopted by init). The book's driver uses it for its notebooks'
kernels as well.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.connection
import signal
import threading
from typing import Any, Callable, Iterator, TypeVar

T = TypeVar("T")


def spawned(take: Callable[[], T | None], worker: Callable[[T, Any], None], jobs: int
            ) -> Iterator[tuple[T, Any, int | None]]:
    """Run ``worker(item, connection)`` for each item ``take()`` gives, ``jobs`` spawned processes at
    a time, and yield ``(item, answer, exit code)`` as each ends: ``answer`` is what the worker sent
    on its connection, or None if its process ended without sending (killed, out of memory).

    ``take()`` is asked whenever a slot is free (None: nothing to start now); the pool ends when
    nothing runs and ``take()`` gives None. Closed early (an interrupt, an error), the generator
    terminates the processes still running, and kills those that do not end within 10 s: none
    outlives it. The spawn context, because fork and JAX's threads do not mix.
    """
    context = multiprocessing.get_context("spawn")
    running: dict[Any, tuple[Any, Any, T]] = {}
    try:
        while True:
            while len(running) < jobs and (item := take()) is not None:
                receive, send = context.Pipe(duplex=False)
                process = context.Process(target=worker, args=(item, send), daemon=True)
                process.start()
                send.close()
                running[process.sentinel] = (process, receive, item)
            if not running:
                return
            for sentinel in multiprocessing.connection.wait(list(running)):
                process, receive, item = running.pop(sentinel)
                try:
                    answer = receive.recv() if receive.poll() else None
                except EOFError:  # the process died while sending
                    answer = None
                process.join()
                receive.close()
                yield item, answer, process.exitcode
    finally:
        for process, _, _ in running.values():
            process.terminate()
        for process, receive, _ in running.values():
            process.join(10)
            if process.is_alive():
                process.kill()
                process.join()
            receive.close()


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM, raised in the main thread by :func:`signals_raise`. A KeyboardInterrupt,
    so that whatever cleans up after Ctrl-C cleans up after either; ``status`` is the exit status
    the command returns (128 + the signal: 130 for SIGINT, 143 for SIGTERM)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.status = 128 + signum


@contextlib.contextmanager
def signals_raise(*signals: int, before: Callable[[int], None] | None = None) -> Iterator[None]:
    """Within: each of ``signals`` raises :class:`Interrupted`, after ``before(signum)`` if given,
    so that the ``finally`` blocks below stop what was started. A signal the process ignores
    (``nohup``, a background job) stays ignored. Python handles signals in the main thread
    only; elsewhere a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        if before is not None:
            before(signum)
        raise Interrupted(signum)

    previous = {s: signal.getsignal(s) for s in signals}
    for s, old in previous.items():
        if old is not signal.SIG_IGN:
            signal.signal(s, handler)
    try:
        yield
    finally:
        for s, old in previous.items():
            signal.signal(s, old if old is not None else signal.SIG_DFL)
