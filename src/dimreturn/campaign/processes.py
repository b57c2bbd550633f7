"""One pool of worker processes and one way of stopping them, for everything that runs work apart.

A sweep trains each run (:mod:`dimreturn.campaign.sweep`) and the cost model times each probe
(:mod:`dimreturn.campaign.costs`) in a process of its own: a fresh spawned process per item, so that JAX's
state (its compiled programs, its memory) never leaks from one to the next, and so that a run
that dies (killed, out of memory) fails only itself. :func:`spawned` is that pool;
:func:`signals_raise` turns SIGINT and SIGTERM into an exception, so that the ``finally`` of
whoever started workers stops them before the command exits (by default SIGTERM ends a process
at once and its workers run on, adopted by init). The book's driver uses it for its notebooks'
kernels as well. Python runs a signal's handler only between bytecodes of the main thread, so a
command inside one long XLA call (a compile, an interval of training: minutes for a probed
HalfCheetah interval) would act on SIGTERM only once the call returns; :func:`ends_when_stuck`
ends such a command from a watchdog thread instead.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.connection
import os
import signal
import socket
import sys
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
        _HANDLED[signum] = _HANDLED.get(signum, 0) + 1  # for the watchdog of ends_when_stuck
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


#: Per signal, how many times a handler of :func:`signals_raise` has run in this process.
_HANDLED: dict[int, int] = {}

#: How long the main thread has to run the handler of a SIGINT or SIGTERM (:func:`ends_when_stuck`).
STUCK_AFTER_S = 10.0
#: How long a command has, from the signal, to end once the handler has run: its clean-up waits
#: at most 10 s per worker process (:func:`spawned`) or per stage for a book's kernels.
CLEANUP_S = 60.0


@contextlib.contextmanager
def ends_when_stuck(said: Callable[[int], str], stuck_after_s: float = STUCK_AFTER_S,
                    cleanup_s: float = CLEANUP_S) -> Iterator[None]:
    """Within: a SIGINT or SIGTERM after which the block has not ended ends the process from a
    watchdog thread: ``stuck_after_s`` after it arrived if no :func:`signals_raise` handler has run
    for it (the main thread is inside one call that does not return to Python, an XLA compile
    or computation, so no ``finally`` can run before it returns), else ``cleanup_s`` after it
    (the handler ran where its exception was lost: Python drops an exception raised in a garbage
    collector's callback, as JAX's ``_xla_gc_callback``, with "Exception ignored in"). For a
    command line, where these signals always mean "stop".

    The watchdog kills the process's descendants (a run's workers and the processes they
    started), prints ``said(signum)`` on stderr and exits with 128 + the signal, as the handled
    signal would. Nothing stored is lost: records and checkpoints are written to a temporary
    file and renamed into place, and a killed run resumes from its last checkpoint.

    The signals reach the watchdog through :func:`signal.set_wakeup_fd`, written by the
    interpreter's C-level handler as the signal arrives, whatever the main thread is doing. Only
    in the main thread, and only when no other wakeup file descriptor is set (an event loop's):
    elsewhere a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    receive, send = socket.socketpair()
    send.setblocking(False)
    previous = signal.set_wakeup_fd(send.fileno(), warn_on_full_buffer=False)
    if previous != -1:  # another wakeup fd is in use (an event loop's): leave it alone
        signal.set_wakeup_fd(previous)
        receive.close()
        send.close()
        yield
        return
    done = threading.Event()
    before = dict(_HANDLED)  # handlers that ran before this block are not this block's

    def watch() -> None:
        arrived: dict[int, int] = {}
        while True:
            try:
                data = receive.recv(64)
            except OSError:
                return
            if not data:  # the write end closed: the block is over
                return
            for signum in data:
                if signum not in (signal.SIGINT, signal.SIGTERM):
                    continue
                arrived[signum] = arrived.get(signum, 0) + 1
                if done.wait(stuck_after_s):
                    return
                if _HANDLED.get(signum, 0) - before.get(signum, 0) >= arrived[signum] and \
                        done.wait(max(cleanup_s - stuck_after_s, 0.0)):
                    return
                _end(signum, said(signum))

    watchdog = threading.Thread(target=watch, name="dimreturn-ends-when-stuck", daemon=True)
    watchdog.start()
    try:
        yield
    finally:
        done.set()
        signal.set_wakeup_fd(-1)
        send.close()
        watchdog.join(1.0)
        receive.close()


def _end(signum: int, said: str) -> None:
    """Kill every descendant of this process, say ``said`` and exit with 128 + ``signum`` at once."""
    import psutil

    with contextlib.suppress(psutil.Error):
        for child in psutil.Process().children(recursive=True):
            with contextlib.suppress(psutil.Error):
                child.kill()
    with contextlib.suppress(Exception):
        print(said, file=sys.stderr, flush=True)
        sys.stdout.flush()
    os._exit(128 + signum)
