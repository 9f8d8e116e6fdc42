"""Faults: interrupted and killed jobs, full disks and read-only folders.

* ``python main.py generate`` and ``python main.py train`` are killed (SIGKILL) and
  interrupted (SIGINT) at seeded random moments, then resumed: files written before a
  kill are never corrupt, and the finished result equals an uninterrupted run's (sample
  files byte for byte, weights and optimizer state bitwise).
* Every writer (data set samples and JSON, model files, training state, cache entries,
  ``predict --out``) on a full disk or in a read-only folder: one clear line naming the
  file, the previous file intact, no temporary file left behind.

A full disk is simulated at the point where a nearly full disk reports it on journalling
file systems with delayed allocation (``fsync``, before the rename); a read-only folder
where it is first noticed (creating the temporary file). Where chmod really makes a
folder read-only (not as root) the real thing is tested too.
"""
from __future__ import annotations

import contextlib
import errno
import json
import os
import random
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from njf import atomic, cli, datagen
from njf.cache import cached, cache_key, load_entry, save_entry
from njf.checkpoint import describe, load_model, save_model
from njf.dataset import Dataset, read_dropped, read_sample, sample_path, write_json, write_sample
from njf.features import FeatureOptions
from njf.mesh import load_mesh, mesh_hash
from njf.model import NJF, JacobianMLP
from njf.runtime import usable_cores
from njf.shapes import critter, save_mesh, sphere
from conftest import time_limit

ROOT = Path(__file__).resolve().parents[1]
GENERATE = ["--seed", "5", "--tolerance", "1e-4", "--quiet"]
TRAIN = ["--epochs", "40", "--batch", "4", "--val", "0.25", "--wks-dim", "8", "--n-eigen", "16", "--hidden", "32",
         "--layers", "4", "--lr", "2e-3", "--patience", "3", "--threads", "1"]


def _env(tmp_path: Path) -> dict:
    return {**os.environ, "NJF_CACHE_DIR": str(tmp_path / "cache"), "OMP_NUM_THREADS": "1"}


def _foreground_signals() -> None:
    """In the child: SIGINT as a job in a terminal gets it. A suite started in the background of a script (``cmd &``)
    inherits SIGINT ignored, and so did every job started here: a Ctrl+C test then saw the job run to its end (exit
    status 0), and the interrupt tests that accept a job which had finished passed without interrupting anything."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(argv, env) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "main.py", *map(str, argv)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_foreground_signals)


def _files(folder: Path) -> dict[str, bytes]:
    """Every file of a data set folder except the manifest (a snapshot of the run that wrote it)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != "manifest.json"}


def _wait_for(predicate, proc: subprocess.Popen, timeout: float = 120.0) -> bool:
    """Poll until ``predicate()`` or the process ends; True if the predicate came first."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.01)
    proc.kill()
    raise AssertionError("the job neither progressed nor ended")


def _interrupt(proc: subprocess.Popen, sig: int) -> tuple[int, str, str]:
    """Send ``sig`` (unless the job already ended); exit status, stderr and stdout."""
    if proc.poll() is None:
        proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    return proc.returncode, err, out


def _clear_temporaries_before(sig: int, folder: Path) -> None:
    """Before a SIGINT or SIGTERM run: remove what an earlier SIGKILLed run left, so what remains is its own."""
    if sig != signal.SIGKILL:
        for stale in folder.rglob(".*"):
            stale.unlink()


def _assert_interrupted_cleanly(rc: int, err: str, sig: int, folder: Path, finished: bool = False) -> None:
    """SIGKILL: nothing to say. SIGINT: ``interrupted``, status 130, no traceback (or the job had finished).
    SIGTERM: ``terminated``, status 143 (Python's default ended at once, leaving the temporary file of a write).
    Either: no temporary file left in ``folder``. A job that had ``finished`` (printed its last line) may die of
    the signal itself: the interpreter's last half second (torch's teardown, with Python's handlers gone) is
    beyond any command's reach, and it then has nothing left to do."""
    if finished and rc == -sig:
        assert "Traceback" not in err, err[-2000:]
    elif sig in (signal.SIGINT, signal.SIGTERM) and rc != 0:
        word, status = ("interrupted", 130) if sig == signal.SIGINT else ("terminated", 143)
        assert rc == status and err.strip().splitlines()[-1:] == [word] and "Traceback" not in err, (rc, err[-2000:])
    if sig != signal.SIGKILL:
        assert not [p.name for p in folder.rglob(".*")], sorted(folder.rglob(".*"))
    if sig == signal.SIGKILL:
        assert rc in (0, -signal.SIGKILL), (rc, err[-2000:])


# ---------------------------------------------------------------------------
# generate


def _check_finished_samples(out: Path) -> int:
    """Every visible sample file is complete and valid; returns how many there are."""
    files = [p for p in (out / "samples").iterdir() if not p.name.startswith(".")] if (out / "samples").exists() else []
    for p in files:
        if p.suffix == ".npz":
            read_sample(p, 18, None)
        else:
            read_dropped(p)
    return len(files)


def _processes_with(marker: str) -> list[int]:
    """Processes whose environment holds ``marker`` (Linux' /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and marker.encode() in (entry / "environ").read_bytes():
                found.append(int(entry.name))
        except OSError:  # ended meanwhile, or not ours
            pass
    return found


TWO_CORES = pytest.mark.skipif(usable_cores() < 2, reason="--jobs 2 runs one worker on one core")


@pytest.mark.parametrize("jobs", [1, pytest.param(2, marks=TWO_CORES)])
def test_generate_killed_and_interrupted_then_resumed_equals_one_run(tmp_path, jobs):
    """With ``--jobs 2`` too: the workers end with the run however it ends (SIGKILL included: Linux signals
    them when their parent dies), and none is left writing."""
    mesh = tmp_path / "critter.obj"
    save_mesh(mesh, *critter(target_faces=2000))
    reference, count = tmp_path / "reference", 10 * jobs ** 2  # two workers are through 10 samples in 0.3 s
    datagen.generate("arap", reference, count, seed=5, mesh=str(mesh), options={"tolerance": 1e-4}, progress=False)
    run = f"{os.getpid()}-{tmp_path.name}"  # every process of these runs has it in its environment
    out, env, marker = tmp_path / "killed", {**_env(tmp_path), "NJF_TEST_RUN": run}, f"NJF_TEST_RUN={run}"
    argv = ["generate", "arap", "--mesh", mesh, "--out", out, *GENERATE, "--count", count, "--jobs", jobs]
    rng = random.Random(6)
    kills = []
    for sig in (signal.SIGKILL, signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        _clear_temporaries_before(sig, out)
        before = _check_finished_samples(out)
        proc = _start(argv, env)
        if _wait_for(lambda: _check_finished_samples(out) > before, proc):
            time.sleep(rng.uniform(0.0, 0.4))  # somewhere inside a later sample's solve or write
        rc, err, said = _interrupt(proc, sig)
        end = time.monotonic() + 30
        while _processes_with(marker) and time.monotonic() < end:
            time.sleep(0.05)
        assert not _processes_with(marker), f"workers left running after {sig.name}"
        _assert_interrupted_cleanly(rc, err, sig, out, finished="already done" in said)
        kills.append((sig.name, rc, _check_finished_samples(out)))
    print(f"generate --jobs {jobs}: (signal, exit status, finished samples) after each run: {kills}")
    assert any(rc != 0 for _, rc, _ in kills), f"no job was interrupted before it finished: {kills}"
    final = subprocess.run([sys.executable, "main.py", *map(str, argv)], cwd=ROOT, env=env, capture_output=True,
                           text=True, timeout=300)
    assert final.returncode == 0, final.stderr[-2000:]
    assert "already done" in final.stdout
    assert _files(out) == _files(reference)
    assert Dataset(out).manifest()["n_corrupt"] == 0
    assert not [p for p in (out / "samples").iterdir() if p.name.startswith(".")]  # no stale temporaries


@TWO_CORES
def test_a_worker_killed_under_generate_is_one_line_and_the_set_resumes(tmp_path):
    """The out-of-memory killer takes one worker of ``generate --jobs 2``: the run stops its other worker and says
    so in one line naming the folder; a rerun finishes the set as one process would have."""
    mesh = tmp_path / "critter.obj"
    save_mesh(mesh, *critter(target_faces=2000))
    out, env = tmp_path / "set", _env(tmp_path)
    argv = ["generate", "arap", "--mesh", mesh, "--out", out, *GENERATE, "--count", 40, "--jobs", 2]
    proc = _start(argv, env)
    children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
    assert _wait_for(lambda: _check_finished_samples(out) > 2, proc)
    workers = [pid for pid in children.read_text().split()  # not multiprocessing's resource tracker
               if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()]
    assert len(workers) == 2
    os.kill(int(workers[0]), signal.SIGKILL)
    rc, err, _ = _interrupt(proc, 0)
    assert rc == 2 and err.strip().splitlines()[-1] == (
        f"error: {out}: a worker process ended with status -9 (killed by SIGKILL, perhaps out of memory) before "
        "finishing its work; rerun to resume"), err[-2000:]
    assert "Traceback" not in err and not [p.name for p in out.rglob(".*")]
    final = subprocess.run([sys.executable, "main.py", *map(str, argv)], cwd=ROOT, env=env, capture_output=True,
                           text=True, timeout=300)
    assert final.returncode == 0, final.stderr[-2000:]
    reference = tmp_path / "reference"
    datagen.generate("arap", reference, 40, seed=5, mesh=str(mesh), options={"tolerance": 1e-4}, progress=False)
    assert _files(out) == _files(reference)


# ---------------------------------------------------------------------------
# train


def _pose_data(path: Path, count: int = 16) -> Path:
    """A small pose data set on an icosphere (bend and twist, as in test_train)."""
    (path / "samples").mkdir(parents=True)
    save_mesh(path / "source.obj", *sphere(2))
    V, F = load_mesh(path / "source.obj")
    rng = np.random.default_rng(1)
    for k in range(count):
        bend, twist = rng.uniform(-0.6, 0.6), rng.uniform(-0.8, 0.8)
        a = twist * V[:, 0]
        y, w = V[:, 1] + bend * V[:, 0] ** 2, V[:, 2]
        X = np.stack([V[:, 0], np.cos(a) * y - np.sin(a) * w, np.sin(a) * y + np.cos(a) * w], axis=1)
        write_sample(sample_path(path, k), np.array([bend, twist]), X, 1, 0.0, 0.0)
    write_json(path / "dataset.json", {
        "format": "njf-dataset", "version": 1, "kind": "pose", "source": "source.obj", "mesh_hash": mesh_hash(V, F),
        "z": {"kind": "pose", "parameters": [{"name": "bend", "min": -0.6, "max": 0.6, "default": 0.0},
                                             {"name": "twist", "min": -0.8, "max": 0.8, "default": 0.0}]},
        "params": {}, "seed": 1, "count": count})
    return path


def _state_file(model: Path) -> Path:
    return Path(str(model) + ".train-state")


def _check_train_files(model: Path) -> int:
    """The model and training state, where present, load; returns the state's epoch (0 without one)."""
    from njf.train import read_state

    if model.exists():
        load_model(model)
    return read_state(_state_file(model))[0]["epoch"] if _state_file(model).exists() else 0


def test_train_killed_and_interrupted_then_resumed_equals_one_run(tmp_path):
    data, env = _pose_data(tmp_path / "data"), _env(tmp_path)
    reference = tmp_path / "reference.safetensors"
    run = subprocess.run([sys.executable, "main.py", "train", "--data", data, "--out", reference, *TRAIN], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    model = tmp_path / "killed.safetensors"
    rng = random.Random(7)
    kills = []
    for sig in (signal.SIGKILL, signal.SIGTERM, signal.SIGINT, signal.SIGKILL):
        _clear_temporaries_before(sig, tmp_path)
        epoch = _check_train_files(model)
        proc = _start(["train", "--data", data, "--out", model, *TRAIN, *(["--resume"] if epoch else [])], env)
        if _wait_for(lambda: _state_file(model).exists() and _check_train_files(model) > epoch, proc):
            time.sleep(rng.uniform(0.0, 0.5))  # inside a later epoch, or while it writes its files
        rc, err, said = _interrupt(proc, sig)
        _assert_interrupted_cleanly(rc, err, sig, tmp_path, finished=said.startswith("wrote ") or "\nwrote " in said)
        kills.append((sig.name, rc, _check_train_files(model)))
    print(f"train: (signal, exit status, epochs in the state) after each run: {kills}")
    assert any(rc != 0 for _, rc, _ in kills), f"no job was interrupted before it finished: {kills}"
    final = subprocess.run([sys.executable, "main.py", "train", "--data", data, "--out", model, *TRAIN, "--resume"],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert final.returncode == 0, final.stderr[-2000:]
    for a, b in ((reference, model), (_state_file(reference), _state_file(model))):
        ta, tb = load_file(str(a)), load_file(str(b))
        assert ta.keys() == tb.keys()
        assert all(torch.equal(ta[k], tb[k]) for k in ta), [k for k in ta if not torch.equal(ta[k], tb[k])]
    history = [load_model(p)[1]["training"]["history"] for p in (reference, model)]
    assert [{k: v for k, v in e.items() if k != "seconds"} for e in history[0]] == \
        [{k: v for k, v in e.items() if k != "seconds"} for e in history[1]]


def test_ctrl_c_while_the_command_loads_is_one_word(tmp_path):
    """SIGINT in the first second (torch imports): a 30-line traceback ending in KeyboardInterrupt, status -2."""
    proc = _start(["generate", "arap", "--out", tmp_path / "set", "--count", "2"], _env(tmp_path))
    time.sleep(0.3)
    rc, err, _ = _interrupt(proc, signal.SIGINT)
    assert (rc, err) == (130, "interrupted\n")
    assert not (tmp_path / "set").exists()


@pytest.mark.parametrize("sig, word, status", [(signal.SIGINT, "interrupted", 130),
                                                (signal.SIGTERM, "terminated", 143)])
def test_a_signal_during_the_imports_is_not_lost(tmp_path, sig, word, status):
    """trimesh imports networkx inside ``try: ... except BaseException``: a Ctrl+C arriving then was eaten, and the
    command ran to its end with status 0 (SIGTERM there ended the process, status -15, without a word). A networkx
    that signals its own process while it is imported puts the signal exactly there."""
    fake = tmp_path / "fake" / "networkx"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text(f"import os\nos.kill(os.getpid(), {int(sig)})\n"
                                      "raise ImportError('no networkx here')\n")
    env = {**_env(tmp_path), "PYTHONPATH": str(tmp_path / "fake")}
    proc = _start(["check", Path(__file__).parent / "data" / "missing.obj"], env)
    _, err = proc.communicate(timeout=120)
    assert (proc.returncode, err) == (status, f"{word}\n")


def test_sigterm_while_the_parsers_are_built_is_one_word(tmp_path):
    """The parsers import torch (a second or two) before any command runs: SIGTERM then ended the process without a
    word, status -15 (seen 1.2-1.8 s into `generate arap`). A parser that signals its own process stands for it."""
    script = ("import os, signal, sys\nfrom njf.cli import main\n"
              "sys.exit(main(['--help'], extra=(lambda sub: os.kill(os.getpid(), signal.SIGTERM),)))\n")
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env=_env(tmp_path), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_foreground_signals)
    _, err = proc.communicate(timeout=120)
    assert (proc.returncode, err) == (143, "terminated\n")


# ---------------------------------------------------------------------------
# Two processes writing the same thing


def test_a_second_writer_is_refused_while_the_first_holds_the_lock(tmp_path):
    from njf.locks import LockedError, held

    lock = tmp_path / ".x.lock"
    with held(lock, "x"):
        with pytest.raises(LockedError, match=rf"^x: another process is writing it now \(it holds {lock}\); wait"):
            with held(lock, "x"):
                pass
        assert lock.exists()
    assert not lock.exists()
    with held(lock, "x"):  # free again; a lock file its killed holder left behind is taken over the same way
        pass
    lock.write_text("")
    with held(lock, "x"):
        pass
    assert not lock.exists()


@pytest.mark.parametrize("taken", [False, True])
def test_a_lock_file_replaced_between_open_and_flock_is_not_the_lock(tmp_path, monkeypatch, taken):
    """The holder removes the lock file as it ends; a newcomer that opened the old file just before then locks a
    file no longer at the path. It must open the path again and lock the file there: the old one held nothing, so
    a writer that had meanwhile created and locked the new file (``taken``) ran beside it."""
    from njf import locks

    lock, real, other = tmp_path / ".x.lock", locks.fcntl.flock, []

    def flock(fd, operation):
        if not other:  # the first lock: the file was removed, and maybe recreated and locked by another writer
            lock.unlink()
            other.append(os.open(lock, os.O_RDWR | os.O_CREAT, 0o644))
            if taken:
                real(other[0], locks.fcntl.LOCK_EX | locks.fcntl.LOCK_NB)
        return real(fd, operation)

    lock.write_text("")  # the old holder's file
    monkeypatch.setattr(locks.fcntl, "flock", flock)
    try:
        if taken:
            with pytest.raises(locks.LockedError, match="x: another process is writing it now"):
                with locks.held(lock, "x"):
                    pass
            assert lock.exists()  # the other writer's file stays
        else:
            with locks.held(lock, "x"):
                probe = os.open(lock, os.O_RDWR)  # the file at the path is the one held now
                try:
                    with pytest.raises(BlockingIOError):
                        real(probe, locks.fcntl.LOCK_EX | locks.fcntl.LOCK_NB)
                finally:
                    os.close(probe)
            assert not lock.exists()
    finally:
        os.close(other[0])
    assert len(other) == 1


@pytest.mark.parametrize("code, locked", [(errno.EACCES, True), (errno.EAGAIN, True), (errno.ENOLCK, False),
                                          (errno.EOPNOTSUPP, False)])
def test_what_flock_errors_mean(tmp_path, monkeypatch, code, locked):
    """EACCES is a conflict where flock is emulated by byte-range locks (it was read as "no locks here", so the
    second writer ran); ENOLCK and EOPNOTSUPP mean a file system without locks: the block runs unlocked."""
    from njf import locks

    def flock(fd, operation):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(locks.fcntl, "flock", flock)
    if locked:
        with pytest.raises(locks.LockedError):
            with locks.held(tmp_path / ".x.lock", "x"):
                pass
    else:
        with locks.held(tmp_path / ".x.lock", "x"):
            pass
        with locks.shared(tmp_path / ".y.lock") as alone:
            assert alone


def test_a_training_into_a_new_folder_is_locked_from_the_start(tmp_path):
    """The lock file beside the model could not be created before the first save made the folder, so a training
    into a new folder, the usual case, ran unlocked; a link to the model and the model are one lock."""
    from njf.locks import LockedError, held
    from njf.train import _writing

    out = tmp_path / "new" / "run" / "m.safetensors"
    with _writing(out, True):
        assert (out.parent / ".m.safetensors.lock").exists()
        with pytest.raises(LockedError):
            with held(out.parent / ".m.safetensors.lock", "again"):
                pass
        (tmp_path / "link.safetensors").symlink_to(out)
        with pytest.raises(LockedError):
            with _writing(tmp_path / "link.safetensors", True):
                pass
    assert not list(tmp_path.rglob(".*"))


def test_a_refused_training_leaves_no_folder_it_created(tmp_path, capsys):
    """`train --out new/sub/m.safetensors` on a folder without a data set was refused, and left new/sub/ behind."""
    (tmp_path / "data").mkdir()
    (tmp_path / "mine").mkdir()
    for out in (tmp_path / "new" / "sub" / "m.safetensors", tmp_path / "mine" / "deeper" / "m.safetensors"):
        assert cli.main(["train", "--data", str(tmp_path / "data"), "--out", str(out), "--epochs", "1"]) == 2
        assert "no such file (not an NJF data set folder)" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data", "mine"] and not list((tmp_path / "mine").iterdir())
    long = tmp_path / ("x" * 300) / "m.safetensors"  # telling whether it exists raises: the destination's check says
    assert cli.main(["train", "--data", str(tmp_path / "data"), "--out", str(long), "--epochs", "1"]) == 2
    assert capsys.readouterr().err == f"error: {long}: cannot write (File name too long)\n"


def test_a_resubmitted_shard_and_a_second_training_into_one_model_are_refused(small, tmp_path, capsys):
    """A second run of a running shard deleted the first one's temporary files at start-up (the first then
    failed: "cannot write (No such file or directory)"); two trainings into one --out left one run's model file
    beside the other's training state, mixed by a later --resume into one model."""
    from njf.locks import LockedError, held
    from njf.train import train

    out = tmp_path / "set"
    run = dict(mesh=str(small / "data" / "source.obj"), handles='{"a": [0], "b": [1]}', options={"tolerance": 1e-4},
               progress=False)
    datagen.generate("arap", out, 4, seed=1, shard="2/2", **run)
    with held(out / "samples" / ".shard-1-of-2.lock", "the running shard"):
        with pytest.raises(LockedError, match=rf"^{out}: shard 1/2: another process is writing it now"):
            datagen.generate("arap", out, 4, seed=1, shard="1/2", **run)
        datagen.generate("arap", out, 4, seed=1, shard="2/2", **run)  # another shard runs beside it
    datagen.generate("arap", out, 4, seed=1, shard="1/2", **run)
    assert len(Dataset(out).indices()) + Dataset(out).dropped() == 4
    assert not [p for p in out.rglob(".*")]
    model = tmp_path / "m.safetensors"
    with held(tmp_path / ".m.safetensors.lock", "the running training"):
        with pytest.raises(LockedError, match=rf"^{model}: another process is writing it now"):
            train(small / "data", model, {"epochs": 1, "wks_dim": 4, "n_eigen": 8, "hidden": 8, "layers": 3},
                  progress=False)
        with pytest.raises(LockedError):  # before its state is read (there is none yet: that error came first)
            train(small / "data", model, {}, resume=True, progress=False)
    assert not model.exists()
    options = {"epochs": 1, "wks_dim": 4, "n_eigen": 8, "hidden": 8, "layers": 3}
    train(small / "data", model, options, progress=False)
    capsys.readouterr()
    train(small / "data", model, options, progress=False)
    assert capsys.readouterr().err.splitlines()[0] == (f"note: {model}.train-state: replacing an earlier run's "
                                                       "training state (--resume continues that run)")


def test_a_run_with_another_mesh_cannot_replace_a_claimed_source(small, tmp_path):
    """Two runs with other meshes into a new folder both wrote source.obj before either wrote dataset.json; the
    first then claimed the folder with its mesh hash beside the other's mesh, and its set was refused ever after.
    (Here the second run's set-up comes between the first's set-up and its samples.)"""
    other = tmp_path / "other.obj"
    V, F = load_mesh(small / "data" / "source.obj")
    save_mesh(other, 1.5 * V, F)
    out, handles, options = tmp_path / "set", '{"a": [0], "b": [1]}', datagen._options("arap", {"tolerance": 1e-4})
    first = datagen._arap_job("arap", out, 1, 2, str(small / "data" / "source.obj"), handles, None, options)
    with pytest.raises(datagen.ds.DatasetError, match="holds a different mesh than the one requested"):
        datagen._arap_job("arap", out, 1, 2, str(other), handles, None, options)
    datagen._run(out, (0, 1), first, progress=False)
    np.testing.assert_array_equal(Dataset(out).source()[0], V)
    assert len(Dataset(out).indices()) + Dataset(out).dropped() == 2 and not list(out.rglob(".*"))


def test_temporaries_are_left_while_another_run_of_the_set_may_be_writing_them(small, tmp_path):
    """Shard locks are per layout: a 1/1 run beside a running 2/2 removed 2/2's live temporary file."""
    from njf.locks import shared

    out = tmp_path / "set"
    run = dict(mesh=str(small / "data" / "source.obj"), handles='{"a": [0], "b": [1]}', options={"tolerance": 1e-4},
               progress=False)
    datagen.generate("arap", out, 2, seed=1, shard="1/2", **run)
    live = out / "samples" / ".000001.npz.x1y2.tmp"
    with shared(out / "samples" / ".running.lock") as alone:  # a 2/2 run, writing sample 1
        assert alone
        live.write_bytes(b"half a sample")
        datagen.generate("arap", out, 2, seed=1, shard="1/1", **run)
        assert live.read_bytes() == b"half a sample"
    datagen.generate("arap", out, 2, seed=1, shard="1/1", **run)  # alone: the left-over is stale now
    assert not live.exists() and not list(out.rglob(".*"))


def test_two_runs_with_other_settings_cannot_both_claim_a_new_folder(tmp_path, monkeypatch):
    """dataset.json was written if a check found none: two runs started at once both passed the check (1 of 15
    tries; every try on a slow file system), each read its own file back, and their samples mixed."""
    spec = {"format": "njf-dataset", "version": 1, "kind": "pose", "source": "source.obj", "mesh_hash": "0" * 64,
            "z": {"kind": "pose", "parameters": [{"name": "bend", "min": -1, "max": 1, "default": 0}]}, "params": {},
            "seed": 1, "count": 2}
    datagen._write_spec(tmp_path, spec)
    monkeypatch.setattr(Path, "exists", lambda self: False)  # the other run checked before this one wrote
    with pytest.raises(datagen.ds.DatasetError, match="holds a data set of another seed; use another --out folder"):
        datagen._write_spec(tmp_path, {**spec, "seed": 2})
    monkeypatch.undo()
    assert json.loads((tmp_path / "dataset.json").read_text())["seed"] == 1
    assert atomic.write_bytes_atomic(tmp_path / "dataset.json", b"x", exclusive=True) is False
    assert json.loads((tmp_path / "dataset.json").read_text())["seed"] == 1 and not list(tmp_path.glob(".*"))


# ---------------------------------------------------------------------------
# Full disks and read-only folders


def _disk_full(monkeypatch):
    """Every atomic write fails as on a full disk (at fsync, before the rename)."""
    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(atomic.os, "fsync", full)


def _read_only(monkeypatch, folder: Path):
    """Creating a file in ``folder`` fails as in a read-only folder."""
    real = atomic.os.open

    def open_(path, flags, *args, **kwargs):
        if flags & os.O_CREAT and Path(path).parent.resolve() == folder.resolve():
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))
        return real(path, flags, *args, **kwargs)

    monkeypatch.setattr(atomic.os, "open", open_)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A model and a data set of 4 handle samples on an icosphere."""
    root = tmp_path_factory.mktemp("small")
    (root / "data" / "samples").mkdir(parents=True)
    save_mesh(root / "data" / "source.obj", *sphere(1))
    V, F = load_mesh(root / "data" / "source.obj")
    for k in range(4):
        write_sample(sample_path(root / "data", k), np.r_[V[0], V[1]] + 0.01 * k, V + 0.01 * k, 1, 0.0, 0.0)
    write_json(root / "data" / "dataset.json", {
        "format": "njf-dataset", "version": 1, "kind": "arap", "source": "source.obj", "mesh_hash": mesh_hash(V, F),
        "z": {"kind": "handles", "handles": [{"name": "a", "rest": V[0].tolist(), "region": [0]},
                                             {"name": "b", "rest": V[1].tolist(), "region": [1]}]},
        "params": {}, "seed": 0, "count": 4})
    opts = FeatureOptions(wks_dim=4, n_eigen=8)
    model = NJF(JacobianMLP(opts.dim, 6, hidden=8, n_layers=3))
    z = {"kind": "handles", "handles": [{"name": "a", "rest": V[0].tolist()}, {"name": "b", "rest": V[1].tolist()}]}
    save_model(root / "model.safetensors", model, describe(model, opts, z, mesh_hash=mesh_hash(V, F)),
               {"source_vertices": V, "source_faces": F, "region.a": np.array([0]), "region.b": np.array([1])})
    return root


def test_eval_of_an_empty_split_says_why(small, tmp_path, capsys):
    """A model trained with --val 0 (or whose held-out draws were all dropped) evaluated with --split val: "no
    finished samples in the val split", of a set whose every sample is finished."""
    from njf.dataset import Dataset
    from njf.evaluate import dataset_identity

    model, desc, extras = load_model(small / "model.safetensors")
    training = {"dataset": dataset_identity(Dataset(small / "data")), "options": {"val": 0.0, "seed": 0}}
    save_model(tmp_path / "m.safetensors", model, {**desc, "training": training}, extras)
    argv = ["eval", "--model", str(tmp_path / "m.safetensors"), "--data", str(small / "data")]
    assert cli.main([*argv, "--split", "val"]) == 2
    assert capsys.readouterr().err == (f"error: {small / 'data'}: this model's val split of the set holds no finished "
                                       "sample (its 4 finished samples are all in the other split); use --split all\n")
    assert cli.main([*argv, "--split", "train", "--json"]) == 0


def _writers(small: Path, out: Path) -> dict:
    """``{writer: (destination, write())}`` for every writer of the project."""
    from njf.train import save_state

    model, desc, extras = load_model(small / "model.safetensors")
    V, F = load_mesh(small / "data" / "source.obj")
    optimizer = torch.optim.Adam(model.parameters())
    return {
        "sample": (out / "000000.npz", lambda: write_sample(out / "000000.npz", np.ones(6), V, 3, 0.0, 1.0)),
        "data set json": (out / "dataset.json", lambda: write_json(out / "dataset.json", {"new": True})),
        "model file": (out / "m.safetensors", lambda: save_model(out / "m.safetensors", model, desc, extras)),
        "training state": (out / "m.safetensors.train-state",
                           lambda: save_state(out / "m.safetensors.train-state", model, optimizer, {"epoch": 1})),
        "cache entry": (out / "entry.npz", lambda: save_entry(out / "entry.npz", "k", {"a": np.arange(5)})),
        "mesh": (out / "out.obj", lambda: save_mesh(out / "out.obj", V, F)),
    }


@pytest.mark.parametrize("fault", ["disk full", "read-only folder"])
def test_every_writer_fails_cleanly_and_keeps_the_previous_file(small, tmp_path, monkeypatch, fault):
    out = tmp_path / "out"
    out.mkdir()
    writers = _writers(small, out)
    for name, (path, _) in writers.items():
        path.write_bytes(b"previous " + name.encode())
    (_disk_full if fault == "disk full" else lambda mp: _read_only(mp, out))(monkeypatch)
    for name, (path, write) in writers.items():
        with pytest.raises(atomic.WriteError) as err:
            write()
        text = str(err.value)
        reason = "No space left on device" if fault == "disk full" else "Permission denied"
        assert text == f"{path}: cannot write ({reason})", (name, text)
        assert path.read_bytes() == b"previous " + name.encode(), name
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p, _ in writers.values())  # no temporaries


def test_every_writer_leaves_an_ordinary_file_under_the_umask(small, tmp_path):
    """The temporary file mkstemp makes is private (0600) and is renamed into place: without the chmod to
    ``0o666 & ~umask`` a model, a sample or a mesh written with umask 022 was unreadable to the group and others."""
    out = tmp_path / "out"
    out.mkdir()
    writers = _writers(small, out)
    for mask, mode in ((0o022, 0o644), (0o027, 0o640)):
        previous = os.umask(mask)
        try:
            for path, write in writers.values():
                write()
        finally:
            os.umask(previous)
        assert {name: stat.S_IMODE(os.stat(path).st_mode) for name, (path, _) in writers.items()} == \
            {name: mode for name in writers}, oct(mask)


def test_an_interrupt_as_the_temporary_file_is_created_leaves_nothing(tmp_path, monkeypatch):
    """tempfile.mkstemp creates its file before it returns the name: a SIGTERM arriving in between (seen once in CI,
    a train killed while it wrote its model) left ``.killed.safetensors.XXXX.safetensors.tmp`` behind unnamed."""
    real = os.open

    def open_then_interrupted(path, flags, *args, **kwargs):
        fd = real(path, flags, *args, **kwargs)
        if flags & os.O_EXCL and os.path.basename(path).startswith(".m.safetensors."):
            os.close(fd)
            raise KeyboardInterrupt  # what Ctrl+C, or SIGTERM through njf.cli, raises just after the file exists
        return fd

    monkeypatch.setattr(atomic.os, "open", open_then_interrupted)
    with pytest.raises(KeyboardInterrupt):
        atomic.write_bytes_atomic(tmp_path / "m.safetensors", b"weights")
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_file_where_a_folder_should_be_is_named(tmp_path):
    """mkdir's own words were "File exists" (a file as the parent) or "Not a directory" (deeper)."""
    (tmp_path / "file").write_text("x")
    for path in (tmp_path / "file" / "m.obj", tmp_path / "file" / "a" / "b" / "m.obj"):
        with pytest.raises(atomic.WriteError) as err:
            atomic.write_bytes_atomic(path, b"new")
        assert str(err.value) == f"{path}: cannot write ({tmp_path / 'file'} is a file, not a folder)"
    assert (tmp_path / "file").read_text() == "x" and sorted(p.name for p in tmp_path.iterdir()) == ["file"]
    os.mkfifo(tmp_path / "pipe")
    with pytest.raises(atomic.WriteError) as err:  # a device or pipe is named as such, not as "a file"
        atomic.write_bytes_atomic(tmp_path / "pipe" / "m.obj", b"new")
    pipe = tmp_path / "pipe"
    assert str(err.value) == f"{pipe / 'm.obj'}: cannot write ({pipe} is a named pipe, not a folder)"


def test_a_name_near_the_length_limit_is_written(tmp_path):
    """A 250-byte name is valid, its temporary ".name.XXXXXXXX.obj.tmp" was not ("File name too long")."""
    path = tmp_path / ("a" * 246 + ".obj")
    atomic.write_bytes_atomic(path, b"new")
    assert path.read_bytes() == b"new" and [p.name for p in tmp_path.iterdir()] == [path.name]


def test_a_destination_that_is_not_a_regular_file_is_refused_and_links_are_written_through(tmp_path):
    """os.replace onto a device or pipe replaced it with a regular file: as root, --out /dev/null broke /dev/null."""
    os.mkfifo(tmp_path / "pipe.obj")
    (tmp_path / "folder.obj").mkdir()
    targets = {"pipe.obj": "a named pipe", "folder.obj": "a directory"}
    with contextlib.suppress(PermissionError):  # a device node needs root (CI and this machine run as root)
        os.mknod(tmp_path / "null.obj", 0o666 | stat.S_IFCHR, os.makedev(1, 3))
        targets["null.obj"] = "a device"
    for name, kind in targets.items():
        with pytest.raises(atomic.WriteError) as err:
            atomic.write_bytes_atomic(tmp_path / name, b"new")
        assert str(err.value) == f"{tmp_path / name}: cannot write (it is {kind}, not a regular file)"
    assert stat.S_ISFIFO(os.stat(tmp_path / "pipe.obj").st_mode) and (tmp_path / "folder.obj").is_dir()
    if "null.obj" in targets:
        assert stat.S_ISCHR(os.stat(tmp_path / "null.obj").st_mode)
    (tmp_path / "real.obj").write_bytes(b"old")
    (tmp_path / "link.obj").symlink_to("real.obj")
    (tmp_path / "dangling.obj").symlink_to(tmp_path / "new" / "made.obj")
    atomic.write_bytes_atomic(tmp_path / "link.obj", b"new")  # the link stays, its target changes
    atomic.write_bytes_atomic(tmp_path / "dangling.obj", b"made")
    assert (tmp_path / "link.obj").is_symlink() and (tmp_path / "real.obj").read_bytes() == b"new"
    assert (tmp_path / "dangling.obj").is_symlink() and (tmp_path / "new" / "made.obj").read_bytes() == b"made"
    assert not [p for p in tmp_path.rglob(".*")]


@pytest.mark.parametrize("fault", ["disk full", "read-only folder"])
def test_commands_report_a_failed_write_in_one_line(small, tmp_path, monkeypatch, capsys, fault):
    """predict --out and generate: exit 2, one line naming the file; the cache only costs a recomputation."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "p.obj").write_bytes(b"previous")
    if fault == "disk full":
        _disk_full(monkeypatch)
    else:
        _read_only(monkeypatch, out)
    argv = ["predict", "--model", small / "model.safetensors", "--mesh", small / "data" / "source.obj", "--out",
            out / "p.obj"]
    assert cli.main(list(map(str, argv))) == 2
    err = capsys.readouterr().err
    reason = "No space left on device" if fault == "disk full" else "Permission denied"
    *notes, line = err.splitlines()  # the full disk also keeps the cache from storing the mesh: said first
    assert line == f"error: {out / 'p.obj'}: cannot write ({reason})"
    assert [n.startswith("note: not cached") and n.endswith(f"({reason})") for n in notes] == \
        ([True] if fault == "disk full" else [])
    assert (out / "p.obj").read_bytes() == b"previous"
    argv = ["generate", "arap", "--mesh", small / "data" / "source.obj", "--handles", '{"a": [0], "b": [1]}',
            "--out", out / "set", "--count", "2", "--quiet"]
    if fault == "read-only folder":
        _read_only(monkeypatch, out / "set")
    assert cli.main(list(map(str, argv))) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"error: {out / 'set'}") and "cannot write" in err, err


WRITE_LIMITED = """
import json, resource, sys
from pathlib import Path
sys.path.insert(0, "tests")
from test_faults import _writers
out = Path(sys.argv[2])
writers = _writers(Path(sys.argv[1]), out)
for name, (path, _) in writers.items():
    path.write_bytes(b"previous " + name.encode())
resource.setrlimit(resource.RLIMIT_FSIZE, (0, resource.RLIM_INFINITY))  # every write to a file now fails (EFBIG)
results = {}
for name, (path, write) in writers.items():
    try:
        write()
        results[name] = [str(path), "no error", "", ""]
    except BaseException as err:
        results[name] = [str(path), type(err).__name__, str(err), path.read_bytes().decode(errors="replace")]
print(json.dumps({"results": results, "left": sorted(p.name for p in out.iterdir())}))
"""


@pytest.fixture(scope="module")
def limited_writes(small, tmp_path_factory):
    """Every writer run in a process whose files may not grow (RLIMIT_FSIZE 0): the kernel refuses each
    write as it refuses one on a full disk, in Python and in native code (safetensors) alike."""
    out = tmp_path_factory.mktemp("limited")
    run = subprocess.run([sys.executable, "-c", WRITE_LIMITED, str(small), str(out)], cwd=ROOT, capture_output=True,
                         text=True, timeout=300, env=_env(out))
    assert run.returncode == 0, run.stderr[-2000:]
    return out, json.loads(run.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("name", [
    "sample", "data set json", "model file", "cache entry", "mesh",
    "training state"])
def test_a_real_failed_write_is_one_line_and_keeps_the_previous_file(limited_writes, name):
    out, report = limited_writes
    path, kind, text, content = report["results"][name]
    assert (kind, text) == ("WriteError", f"{path}: cannot write (File too large)")
    assert content == f"previous {name}"
    assert not [p for p in report["left"] if p.startswith(".")]  # no temporaries


def test_a_full_cache_folder_costs_only_a_recomputation(tmp_path, monkeypatch):
    calls = []

    def build():
        calls.append(1)
        return {"x": np.arange(4.0)}

    key = cache_key("full")
    save_entry(tmp_path / f"{key}.npz", key, {"x": np.arange(4.0)})
    previous = (tmp_path / f"{key}.npz").read_bytes()
    other = cache_key("other")
    _disk_full(monkeypatch)
    reasons = []
    arrays, hit = cached(other, build, tmp_path, reasons.append)
    assert not hit and calls == [1] and np.array_equal(arrays["x"], np.arange(4.0))
    assert reasons == [f"{tmp_path / other}.npz: cannot write (No space left on device)"]
    assert (tmp_path / f"{key}.npz").read_bytes() == previous and load_entry(tmp_path / f"{key}.npz", key)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{key}.npz"]


def test_prepare_says_when_the_cache_cannot_be_written(tmp_path, monkeypatch, capsys):
    """NJF_CACHE_DIR naming a file: prepare said "computed and cached" though nothing was stored."""
    from njf import cli

    (tmp_path / "file").write_text("x")
    monkeypatch.setenv("NJF_CACHE_DIR", str(tmp_path / "file"))
    save_mesh(tmp_path / "m.obj", *sphere(1))
    assert cli.main(["prepare", str(tmp_path / "m.obj"), "--wks-dim", "4", "--n-eigen", "8"]) == 0
    out, err = capsys.readouterr()
    assert "; computed (operators" in out and "cached" not in out
    assert err.startswith("note: not cached, so the next open computes it again: ") and err.count("\n") == 1
    assert err.rstrip().endswith(f"cannot write ({tmp_path / 'file'} is a file, not a folder)")


def test_the_cache_folder_without_a_home_folder(tmp_path, monkeypatch, capsys):
    """``docker run --user 1000`` (a user id /etc/passwd does not list) with HOME unset: Path.home() raised
    RuntimeError, a traceback from every command that prepares a mesh; HOME="" put the cache at /.cache/njf."""
    import pwd

    from app import recent
    from njf.cache import default_cache_dir

    for name in ("NJF_CACHE_DIR", "XDG_CACHE_HOME", "NJF_CONFIG_DIR", "HOME"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(pwd, "getpwuid", lambda uid: (_ for _ in ()).throw(KeyError(uid)))
    assert default_cache_dir() is None and recent.default_path() is None  # the recent list stays in memory
    reasons = []
    arrays, hit = cached(cache_key("x"), lambda: {"x": np.arange(3.0)}, None, reasons.append)
    assert not hit and reasons == ["no cache folder: there is no home folder; set NJF_CACHE_DIR"]
    save_mesh(tmp_path / "m.obj", *sphere(1))
    assert cli.main(["prepare", str(tmp_path / "m.obj"), "--wks-dim", "4", "--n-eigen", "8"]) == 0
    assert capsys.readouterr().err == ("note: not cached, so the next open computes it again: no cache folder: "
                                       "there is no home folder; set NJF_CACHE_DIR\n")
    monkeypatch.setenv("HOME", "")
    monkeypatch.setattr(pwd, "getpwuid", lambda uid: type("Entry", (), {"pw_dir": str(tmp_path / "me")}))
    assert default_cache_dir() == tmp_path / "me" / ".cache" / "njf"  # the database's entry, not "/"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative")  # the XDG specification: ignored unless absolute
    assert default_cache_dir() == tmp_path / "me" / ".cache" / "njf"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "xdg" / "njf"
    monkeypatch.setenv("NJF_CACHE_DIR", str(tmp_path / "mine"))
    assert default_cache_dir() == tmp_path / "mine"


def test_a_cache_entry_that_cannot_be_read_is_a_miss(tmp_path, monkeypatch):
    """A named pipe at an entry's path hung every prepare of that mesh; a cache folder the user may not search
    (PermissionError from the existence check) ended the command instead of computing."""
    from njf import cache

    key = cache_key("pipe")
    os.mkfifo(tmp_path / f"{key}.npz")
    reasons, start = [], time.perf_counter()
    with time_limit(5):  # the alarm ends a blocked read with an exception, which the reader takes for a miss:
        arrays, hit = cached(key, lambda: {"x": np.arange(3.0)}, tmp_path, reasons.append)
    assert time.perf_counter() - start < 2.5  # hence the clock
    assert not hit and np.array_equal(arrays["x"], np.arange(3.0))
    assert reasons == [f"{tmp_path / key}.npz: cannot write (it is a named pipe, not a regular file)"]

    def denied(path):
        raise PermissionError(errno.EACCES, "Permission denied", str(path))

    monkeypatch.setattr(cache, "open_regular", denied)  # what a folder without search permission gives (not root)
    key = cache_key("denied")
    arrays, hit = cached(key, lambda: {"x": np.arange(3.0)}, tmp_path)
    assert not hit and np.array_equal(arrays["x"], np.arange(3.0))


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_really_read_only_folder(small, tmp_path, capsys):
    out = tmp_path / "ro"
    out.mkdir()
    (out / "p.obj").write_bytes(b"previous")
    out.chmod(0o555)
    try:
        argv = ["predict", "--model", small / "model.safetensors", "--mesh", small / "data" / "source.obj", "--out",
                out / "p.obj"]
        assert cli.main(list(map(str, argv))) == 2
        assert capsys.readouterr().err == f"error: {out / 'p.obj'}: cannot write (Permission denied)\n"
        assert cli.main(["generate", "arap", "--mesh", str(small / "data" / "source.obj"), "--handles",
                         '{"a": [0], "b": [1]}', "--out", str(out / "set"), "--count", "1", "--quiet"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and str(out / "set") in err
        assert (out / "p.obj").read_bytes() == b"previous" and sorted(os.listdir(out)) == ["p.obj"]
    finally:
        out.chmod(0o755)


# ---------------------------------------------------------------------------
# Memory over a long drag


def test_the_compiled_live_path_allocates_nothing_per_frame():
    """Python-level allocations that survive frames (what ``bench --soak`` sees as a slow RSS climb), over the
    second thousand frames of a drag: a leak keeps growing there, bounded caches have stopped. The frames run
    the graph compiled (frozen) at construction: none of them compiles again."""
    import tracemalloc

    from torch._dynamo.utils import counters

    from njf.inference import Predictor
    from njf.preprocess import prepare

    mesh = prepare(*sphere(3), FeatureOptions(wks_dim=8, n_eigen=16))
    torch.manual_seed(0)
    predictor = Predictor(JacobianMLP(mesh.features.shape[1], 6).eval(), mesh, Predictor.fastest_options())
    z = np.zeros(6, dtype=np.float32)

    def drag(frames):
        for i in range(frames):
            z[0] = 0.001 * i
            predictor.predict(z)

    drag(50)
    graphs = counters["stats"]["unique_graphs"]
    tracemalloc.start()
    try:
        drag(1000)  # caches that fill up and stop (torch's own) fill up here
        before = tracemalloc.take_snapshot()
        drag(1000)
        grown = sum(s.size_diff for s in tracemalloc.take_snapshot().compare_to(before, "filename"))
    finally:
        tracemalloc.stop()
    # 100 bytes a frame: 36 MB over an hour at 100 Hz. Measured: about 170-350 B/frame when every frame entered
    # Inductor's config patch, 0-20 KB in all without it (torch's allocator and caches fluctuate).
    assert predictor.compile_error is not None or counters["stats"]["unique_graphs"] == graphs
    assert grown < 100_000, f"{grown} bytes kept over 1000 frames ({predictor.compile_error or 'compiled'})"


def test_the_benchmark_measures_one_small_size_and_prints_ratios():
    """``bench`` on a small critter: every backend's factor and solve, each live mode's deviation from fp32
    eager, libigl ARAP; the printout has the ratios, and a GPU record (present where CUDA is) gets its line."""
    from njf import bench
    from njf.factorization import available_backends

    rec = bench.bench_size(2000, wks=False, repeat=3, arap_iterations=2)
    assert set(rec["solve_s"]) == set(available_backends()) and all(t > 0 for t in rec["solve_s"].values())
    assert rec["max_dev"]["float32"] == 0 and 0 < rec["max_dev"]["bfloat16"] < 5e-3
    # the MLP and the frame come from the same calls: the MLP was timed in a loop of its own, and read 112 ms
    # inside a frame of 94
    assert all(0 < rec["mlp_s"][m] <= rec["frame_s"][m] for m in rec["frame_s"])
    assert (rec["arap_repeat"], rec["repeat"]) == (3, 3)  # ARAP was timed once, ours as a median of 10
    rec["gpu"] = {"device": "Test GPU", "frame_s": 0.01, "solve_s": 0.002, "resident": True, "max_dev": 1e-6}
    text = bench.format_record(rec)
    assert "faster than superlu" in text and "ARAP x2" in text and "(median of 3; ours of 3)" in text
    assert "GPU Test GPU: frame fp32 eager" in text and "100.0 Hz; the paper: 84-142 Hz on a V100" in text
    assert bench._ratio(0.2, 0.1, "ARAP") == "  2.0x slower than ARAP"  # it read "0.5x faster"
    assert bench._ratio(0.1, 0.3, "ARAP") == "  3.0x faster than ARAP"
    target = {**rec, "target_faces": 20_000, "threads": 1}
    assert "target 16 ms: set for 2 threads, not 1" in bench.format_record(target)
    assert "target 16 ms: MISSED" in bench.format_record({**target, "threads": 2, "frame_s": {"float32": 0.02},
                                                          "mlp_s": {"float32": 0.01}, "max_dev": {"float32": 0.0}})


def test_the_benchmark_json_says_what_machine_it_measured(tmp_path):
    from njf import bench

    bench.run((2000,), wks=False, repeat=1, json_path=tmp_path / "b.json", echo=lambda line: None)
    record = json.loads((tmp_path / "b.json").read_text())
    assert set(record) == {"machine", "sizes"} and record["sizes"][0]["faces"] > 1500
    assert {"cpu", "native_bf16", "threads", "torch", "numpy", "date", "malloc_tuned"} <= set(record["machine"])


def test_a_file_name_with_a_nul_byte_is_no_such_file(tmp_path):
    """No file can have a NUL byte in its name, and the operating system's calls raise ``ValueError: embedded null
    byte``: a preset naming "\\u0000" as a method's model, or a data set whose ``source`` held one, ended in that
    traceback (hypothesis found the preset in a fresh environment)."""
    from app.preset import from_dict
    from njf.errors import MeshError, OptionsError
    from njf.files import read_regular, regular_size, what_is_at

    for call in (read_regular, regular_size):
        with pytest.raises(FileNotFoundError, match="a file name cannot hold a NUL byte"):
            call(tmp_path / "a\0b.obj")
    assert what_is_at(tmp_path / "a\0b") is None
    preset = json.loads((ROOT / "presets" / "compare-arap" / "preset.json").read_text())
    preset["methods"][1]["model"] = "model\0.safetensors"
    with pytest.raises(OptionsError, match=r"^methods\[1\]\.model: no such file 'model\\x00\.safetensors' "
                                           r"\(a file name cannot hold a NUL byte\)$"):
        from_dict(preset, ROOT / "presets" / "compare-arap")
    data = tmp_path / "set"
    save_mesh(tmp_path / "ball.obj", *sphere(1))
    datagen.generate("arap", data, 1, seed=0, mesh=str(tmp_path / "ball.obj"), handles='{"a": [0], "b": [5]}',
                     options={"tolerance": 1e-3, "max_displacement": 0.01}, progress=False)
    spec = json.loads((data / "dataset.json").read_text())
    (data / "dataset.json").write_text(json.dumps({**spec, "source": "sou\0rce.obj"}))
    with pytest.raises(MeshError, match=r"rce\.obj: no such file$"):
        Dataset(data).source()
