"""Work items computed by several processes of this machine (``generate --jobs``).

Each process is started fresh (``spawn``: no copy of this process's threads, locks or torch state), builds its
own state once (for a generator: the mesh, its solver, TetGen's tetrahedra) and is then given one item at a time,
the next as soon as it returns a result, so that slow items (an ARAP draw that folds takes twice the iterations
of one that does not) do not leave the other processes idle. Results come back in the order they finish. Each
worker talks to this process through a pipe of its own: no semaphores, which a killed worker would leave behind
(multiprocessing's queues then made its resource tracker warn about "leaked semaphore objects" after the run).

Interruption: the workers start with SIGINT ignored, so a Ctrl+C reaches this process only, which ends its
workers with SIGTERM when it stops for any reason (an interrupt, SIGTERM, a worker's error); a worker turns
SIGTERM into :class:`KeyboardInterrupt`, so a file it is writing atomically is finished or removed, never left
half written. A worker whose parent is gone (killed with SIGKILL) gets SIGTERM from Linux (``prctl``), and
elsewhere stops at its next item (the pipe is closed).
"""
from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import multiprocessing.connection
import pickle
import signal
import traceback
from typing import Any, Callable, Iterable

from .cli import terminate_as_interrupt
from .errors import NJFError

#: Seconds a worker is given to end after SIGTERM before it is killed.
_GRACE = 30.0
#: Linux's prctl option that signals a process when its parent ends.
_PR_SET_PDEATHSIG = 1


class WorkerError(NJFError):
    """A worker process ended without reporting: killed (out of memory, a signal) or crashed in native code."""


def map_in_processes(build: Callable[..., Any], args: tuple, compute: Callable[[Any, Any], Any],
                     items: Iterable, jobs: int, on_result: Callable[[Any], None]) -> None:
    """Call ``compute(state, item)`` for every item in ``jobs`` new processes, ``state = build(*args)`` once in each.

    Parameters
    ----------
    build, compute : callable
        Module-level functions (they are sent to the workers by name); ``args`` and the items and results
        must pickle. Like any code that starts processes, a script calling this from its top level needs an
        ``if __name__ == "__main__":`` guard (each worker imports the script's main module).
    items : iterable
    jobs : int
        Worker processes, at least 1.
    on_result : callable
        Called here with each result as it arrives.

    Raises
    ------
    NJFError
        What a worker raised (the same exception; other exceptions arrive as a :class:`RuntimeError` holding
        the worker's traceback), or :class:`WorkerError` for a worker that died.
    """
    pending = list(items)
    if not pending:
        return
    pending.reverse()  # taken from the end: in the given order
    ctx = multiprocessing.get_context("spawn")
    workers, started, finished = {}, [], False
    try:
        with _started():
            for _ in range(max(1, min(jobs, len(pending)))):
                mine, theirs = ctx.Pipe()  # a pipe per worker: no semaphores left behind by a killed one
                w = ctx.Process(target=_work, args=(build, args, compute, theirs), daemon=True)
                w.start()
                started.append(w)
                theirs.close()
                workers[mine] = w
        while workers:
            for conn in multiprocessing.connection.wait(list(workers)):
                try:
                    what, payload = conn.recv()
                except EOFError:
                    w = workers[conn]
                    w.join(_GRACE)
                    raise WorkerError(f"a worker process ended with status {w.exitcode} "
                                      f"({_status(w.exitcode)}) before finishing its work") from None
                if what == "error":
                    raise payload
                if what == "result":
                    on_result(payload)
                if pending:  # "ready" or "result": it wants the next item
                    conn.send(pending.pop())
                else:
                    conn.send(_END)
                    del workers[conn]
                    conn.close()
        finished = True
    finally:
        _stop(started, finished)


@contextlib.contextmanager
def _started():
    """SIGINT ignored while workers start (they inherit it, and a Ctrl+C at their start gave a traceback from
    each); outside the main thread, where signals cannot be set, nothing changes."""
    try:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _status(code: int) -> str:
    """A process exit status in words."""
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}" + (", perhaps out of memory" if -code == 9 else "")
        except ValueError:
            return f"killed by signal {-code}"
    return "exited with an error"


def _stop(workers: list, finished: bool) -> None:
    """End the workers: SIGTERM to those still running (unless they all were told the work is ``finished`` and
    are ending by themselves), then SIGKILL to any still there after :data:`_GRACE` seconds."""
    if not finished:
        for w in workers:
            if w.is_alive():
                w.terminate()
    for w in workers:
        w.join(_GRACE)
        if w.is_alive():
            w.kill()
            w.join()


class _End:
    """The marker that tells a worker there are no more items."""


_END = _End()


def _die_with_parent() -> None:
    """Ask Linux to send this process SIGTERM when its parent ends, however it ends (elsewhere nothing: the
    worker then stops when its next message finds the pipe closed)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


def _work(build, args, compute, conn) -> None:
    """A worker's life: build the state, then answer each item with its result until the end marker.

    It starts with SIGINT ignored (:func:`_started`), so that a Ctrl+C reaches only the parent, which then ends
    it with SIGTERM, here a :class:`KeyboardInterrupt` (the commands' own :func:`njf.cli.terminate_as_interrupt`)
    until the work is over, and SIGTERM's default after: nothing is being written then. A parent that is gone
    closes the pipe, which ends it too."""
    try:
        with terminate_as_interrupt():
            _die_with_parent()
            _serve(build, args, compute, conn)
    except (KeyboardInterrupt, EOFError, BrokenPipeError):
        pass


def _serve(build, args, compute, conn) -> None:
    """:func:`_work` once its signals are set."""
    try:
        state = build(*args)
        conn.send(("ready", None))
        while not isinstance(item := conn.recv(), _End):
            conn.send(("result", compute(state, item)))
    except (EOFError, BrokenPipeError):  # the parent is gone: nobody to tell
        raise
    except Exception as err:
        if not isinstance(err, NJFError):
            err = RuntimeError(f"in a worker process:\n{traceback.format_exc()}")
        try:
            pickle.dumps(err)
        except Exception:  # an exception that cannot travel would end the worker with a traceback instead
            err = RuntimeError(f"in a worker process:\n{traceback.format_exc()}")
        conn.send(("error", err))
