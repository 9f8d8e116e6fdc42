"""A background thread that runs only the newest request: older pending ones are dropped.

The viewer asks for a new prediction on every mouse move, far more often than a
large mesh can be predicted. :class:`LatestWorker` keeps at most one request
waiting; a newer one replaces it (the replaced one is *coalesced* and never
runs), and :meth:`LatestWorker.poll` hands back only the newest finished result.
Jobs that take long (ground truth) can be cancelled: each job receives a
``cancelled()`` callable to check between steps, and a superseding request
cancels the running one.

Jobs never raise into the caller: an :class:`njf.NJFError` becomes a
:class:`Finished` with its one-line message, any other exception a message
naming its type, so a failing job shows a line in the viewer instead of
ending it.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from njf.errors import NJFError

Job = Callable[[Callable[[], bool]], Any]


@dataclass(frozen=True, eq=False)
class Finished:
    """The outcome of one job.

    Attributes
    ----------
    request : int
        The number :meth:`LatestWorker.submit` returned for it.
    value : object
        What the job returned (``None`` on error or cancellation).
    error : str or None
        One-line message of the failure.
    cancelled : bool
        The job saw ``cancelled()`` turn true and returned early; ``value`` is dropped.
    seconds : float
        Run time of the job.
    """

    request: int
    value: Any
    error: str | None
    cancelled: bool
    seconds: float


def error_line(err: BaseException) -> str:
    """One line for the user: an NJFError's own message, else the exception type and first line."""
    text = " ".join(str(err).split())
    return text if isinstance(err, NJFError) else f"internal error: {type(err).__name__}: {text}"


class _Token:
    """Cancellation flag of one request."""

    def __init__(self):
        self.flag = False

    def __call__(self) -> bool:
        return self.flag


class LatestWorker:
    """Run submitted jobs one at a time, newest first, dropping the ones overtaken while waiting.

    Parameters
    ----------
    name : str
        Thread name (shows in debuggers and profilers).
    threaded : bool
        ``False`` runs each job inside :meth:`submit` (deterministic tests, tiny meshes).

    Attributes
    ----------
    submitted, ran, coalesced, cancelled : int
        Counters: requests made, jobs run, requests dropped unrun, runs cancelled.
    """

    def __init__(self, name: str, threaded: bool = True):
        self.name, self.threaded = name, threaded
        self.submitted = self.ran = self.coalesced = self.cancelled = 0
        self._cond = threading.Condition()
        self._pending: tuple[int, Job, _Token] | None = None
        self._running: _Token | None = None
        self._finished: Finished | None = None
        self._closed = False
        self._thread: threading.Thread | None = None

    def submit(self, job: Job, supersede: bool = False) -> int:
        """Queue ``job(cancelled) -> value``, replacing any request still waiting.

        Parameters
        ----------
        job : callable
        supersede : bool
            Also cancel the job now running (its result is then dropped).

        Returns
        -------
        int
            The request number (increasing).
        """
        with self._cond:
            if self._closed:
                raise RuntimeError(f"worker {self.name!r} is closed")
            self.submitted += 1
            request, token = self.submitted, _Token()
            if self._pending is not None:
                self._pending[2].flag = True
                self.coalesced += 1
            if supersede and self._running is not None:
                self._running.flag = True
            self._pending = (request, job, token)
            if self.threaded:
                if self._thread is None:
                    self._thread = threading.Thread(target=self._loop, name=self.name, daemon=True)
                    self._thread.start()
                self._cond.notify_all()
                return request
        self._run_pending()
        return request

    def cancel(self) -> None:
        """Drop the waiting request and cancel the running one."""
        with self._cond:
            if self._pending is not None:
                self._pending[2].flag = True
                self._pending = None
                self.coalesced += 1
            if self._running is not None:
                self._running.flag = True

    def poll(self) -> Finished | None:
        """The newest finished job not yet handed out (cancelled runs are never handed out)."""
        with self._cond:
            done, self._finished = self._finished, None
            return done

    @property
    def running(self) -> bool:
        """A job is running now."""
        with self._cond:
            return self._running is not None

    @property
    def busy(self) -> bool:
        """A job is running or waiting."""
        with self._cond:
            return self._pending is not None or self._running is not None

    def wait(self, timeout: float = 60.0) -> bool:
        """Block until no job is running or waiting; ``False`` if ``timeout`` seconds passed first."""
        end = time.monotonic() + timeout
        with self._cond:
            while self._pending is not None or self._running is not None:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def close(self) -> None:
        """Cancel everything and stop the thread (it finishes the step it is in)."""
        self.cancel()
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)

    def _loop(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
            self._run_pending()

    def _run_pending(self) -> None:
        with self._cond:
            if self._pending is None:
                return
            request, job, token = self._pending
            self._pending, self._running = None, token
        t = time.perf_counter()
        value, error = None, None
        try:
            value = job(token)
        except Exception as err:  # noqa: BLE001 - a failing job becomes a message, never a crash
            error = error_line(err)
        done = Finished(request, None if token.flag else value, error, token.flag, time.perf_counter() - t)
        with self._cond:
            self._running = None
            self.ran += 1
            if token.flag:
                self.cancelled += 1
            else:
                self._finished = done
            self._cond.notify_all()
