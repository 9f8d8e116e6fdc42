"""njf.parallel: items computed in worker processes, errors and deaths reported, nothing left running."""
import multiprocessing
import os
import signal

import pytest

from njf.errors import MeshError
from njf.parallel import WorkerError, map_in_processes


def _offset(value):
    return {"offset": value, "pid": os.getpid()}


def _add(state, item):
    return item + state["offset"], state["pid"]


def _fail_on_three(state, item):
    if item == 3:
        raise MeshError(f"bad.obj: item {item} is broken")
    return item


def _divide(state, item):
    return 1 / (item - 2)


def _die_on_two(state, item):
    if item == 2:
        os.kill(os.getpid(), signal.SIGKILL)
    return item


def _sigint_ignored(state, item):
    return signal.getsignal(signal.SIGINT) == signal.SIG_IGN


def _run(compute, items, jobs=2):
    results = []
    map_in_processes(_offset, (10,), compute, items, jobs, results.append)
    return results


def test_every_item_once_each_process_builds_its_state_once():
    results = _run(_add, range(40), jobs=3)
    assert sorted(r for r, _ in results) == list(range(10, 50))
    pids = {pid for _, pid in results}
    assert 1 <= len(pids) <= 3 and os.getpid() not in pids
    assert not multiprocessing.active_children()


def test_no_items_and_more_jobs_than_items():
    assert _run(_add, [], jobs=4) == []
    assert [r for r, _ in _run(_add, [5], jobs=4)] == [15]


def test_a_worker_error_is_raised_here_as_itself_and_the_workers_end():
    with pytest.raises(MeshError, match=r"^bad\.obj: item 3 is broken$"):
        _run(_fail_on_three, range(8))
    assert not multiprocessing.active_children()


def test_an_unexpected_exception_carries_the_workers_traceback():
    with pytest.raises(RuntimeError, match=r"(?s)in a worker process:.*ZeroDivisionError"):
        _run(_divide, range(5))
    assert not multiprocessing.active_children()


def test_a_killed_worker_is_reported_not_waited_for():
    with pytest.raises(WorkerError, match=r"ended with status -9 \(killed by SIGKILL, perhaps out of memory\)"):
        _run(_die_on_two, range(6))
    assert not multiprocessing.active_children()


def test_workers_ignore_sigint_and_this_process_keeps_its_handler():
    """A Ctrl+C reaches the parent only (which ends the workers with SIGTERM): a worker that got it while starting
    printed a traceback."""
    before = signal.getsignal(signal.SIGINT)
    assert _run(_sigint_ignored, range(4)) == [True] * 4
    assert signal.getsignal(signal.SIGINT) is before
