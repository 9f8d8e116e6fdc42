"""Shared fixtures: real meshes from ../shared/meshes (skipped when absent) and small synthetic ones."""
from __future__ import annotations

import contextlib
import os
import signal
import textwrap
from pathlib import Path

import igl
import numpy as np
import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"


def shared_mesh(rel: str):
    """(V, F) of a file under ../shared/meshes, or skip the test."""
    path = SHARED / rel
    if not path.exists():
        pytest.skip(f"{path} not available")
    V, F = igl.read_triangle_mesh(str(path))
    return np.ascontiguousarray(V, dtype=np.float64), np.ascontiguousarray(F, dtype=np.int64)


DEFORM = ["deform/libigl-tutorial-data/decimated-knight.off", "deform/common-3d-test-models/spot.obj",
          "deform/libigl-tutorial-data/fertility.off", "deform/odedstein-meshes/armadillo.obj"]


def two_components():
    """Knight and spot side by side: a real two-component mesh."""
    V1, F1 = shared_mesh(DEFORM[0])
    V2, F2 = shared_mesh(DEFORM[1])
    V2 = V2 + np.array([3.0, 0.0, 0.0])
    return np.vstack([V1, V2]), np.vstack([F1, F2 + len(V1)])


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path, monkeypatch):
    """Every test gets its own on-disk cache folder and viewer settings folder (the recent-files list)."""
    monkeypatch.setenv("NJF_CACHE_DIR", str(tmp_path / "njf-cache"))
    monkeypatch.setenv("NJF_CONFIG_DIR", str(tmp_path / "njf-config"))


@pytest.fixture
def knight():
    return shared_mesh(DEFORM[0])


def slow_enabled() -> bool:
    return os.environ.get("NJF_SLOW") == "1"


@contextlib.contextmanager
def time_limit(seconds: float):
    """Fail instead of hanging (the alarm interrupts Python code, not a stuck C call)."""
    def expire(signum, frame):
        raise TimeoutError(f"took longer than {seconds} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


#: The start of a test script that opens the viewer's window headlessly (EGL) at 1280 x 800; it exits 77
#: (the caller skips) where EGL is unavailable.
EGL_WINDOW = textwrap.dedent("""
    import sys
    import numpy as np
    import polyscope as ps
    import polyscope.imgui as psim
    from app import viewer

    ps.set_allow_headless_backends(True)
    try:
        viewer.init("openGL3_egl")
    except Exception as e:
        print(e)
        sys.exit(77)
    ps.set_window_size(1280, 800)
    ps.set_frame_tick_limit_fps_mode("ignore_limits")
""")


@contextlib.contextmanager
def module_folder(tmp_path_factory, name: str):
    """A module-wide folder with its own NJF cache (module fixtures run before the per-test cache fixture)."""
    root = tmp_path_factory.mktemp(name)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("NJF_CACHE_DIR", str(root / "cache"))
        yield root


@pytest.fixture(scope="module")
def work(tmp_path_factory, request):
    """A module-wide folder (named for the test module) with its own NJF cache."""
    with module_folder(tmp_path_factory, request.module.__name__.rsplit(".", 1)[-1]) as root:
        yield root
