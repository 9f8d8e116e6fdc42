"""``python main.py bench``: where an inference frame goes, at several mesh sizes.

For each procedural critter of about 5K, 20K, 100K and 400K triangles it prints
preprocessing (operators, WKS, factorization per backend), the Poisson solve
per backend (3 right-hand sides) with its ratio to SuperLU, the MLP in each
precision/compilation mode, the whole frame (MLP + solve, what the viewer
runs per handle move) and libigl's ``arap_solve`` on the same mesh with six
handle regions, as ratios. Weights are random: timing does not depend on them.
"""
from __future__ import annotations

import json
import time

import numpy as np

from .factorization import available_backends, factorize
from .features import FeatureOptions, centroid_features, vertex_wks
from .inference import InferenceOptions, Predictor
from .operators import MeshOperators, bbox_diagonal
from .poisson import PoissonSolver
from .preprocess import PreparedMesh

SIZES = (5_000, 20_000, 100_000, 400_000)
TARGET_MS = {20_000: 16.0, 100_000: 50.0}  # issue targets for a whole frame on 2 cores


def _best_of(fn, repeat: int, warmup: int = 2) -> float:
    """Median seconds of ``repeat`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def _handles(V: np.ndarray) -> np.ndarray:
    from .shapes import critter_handle_regions

    return np.concatenate(list(critter_handle_regions(V).values())).astype(np.int64)


def _arap_seconds(V: np.ndarray, F: np.ndarray, b: np.ndarray, iterations: int) -> tuple[float, float]:
    """libigl ARAP: (precomputation, ``iterations`` iterations of ``arap_solve``) in seconds."""
    import igl

    data = igl.ARAPData()
    data.max_iter = iterations
    t = time.perf_counter()
    igl.arap_precomputation(V, F, 3, b.astype(np.int32), data)
    pre = time.perf_counter() - t
    bc = V[b] + np.array([0.0, 0.05, 0.0]) * np.ptp(V, axis=0).max()
    t = time.perf_counter()
    igl.arap_solve(bc, data, V.copy())
    return pre, time.perf_counter() - t


def bench_size(target_faces: int, wks: bool = True, compile_modes: bool = False, repeat: int = 10,
               arap_iterations: int = 10) -> dict:
    """Measure one mesh size; returns a JSON-able record (seconds)."""
    import torch

    from .model import JacobianMLP
    from .shapes import critter

    V, F = critter(target_faces=target_faces)
    rec: dict = {"target_faces": target_faces, "vertices": len(V), "faces": len(F), "threads": torch.get_num_threads()}
    t = time.perf_counter()
    ops = MeshOperators.build(V, F)
    rec["operators_s"] = time.perf_counter() - t
    opts = FeatureOptions() if wks else FeatureOptions(wks_dim=0)
    t = time.perf_counter()
    w = vertex_wks(ops, opts) if wks else np.zeros((len(V), 0))
    rec["wks_s"] = time.perf_counter() - t
    feats = centroid_features(ops, np.zeros((len(V), 50)) if not wks else w)  # MLP input always 56 wide

    free = np.setdiff1d(np.arange(len(V)), ops.pinned)
    Lff = ops.laplacian[free][:, free]
    b3 = np.random.default_rng(0).standard_normal((len(free), 3))
    rec["factor_s"], rec["solve_s"] = {}, {}
    for be in available_backends():
        t = time.perf_counter()
        fac = factorize(Lff, be)
        rec["factor_s"][be] = time.perf_counter() - t
        rec["solve_s"][be] = _best_of(lambda: fac.solve(b3), repeat)
        fac = None  # free this factorization before the next backend builds its own

    solver = PoissonSolver(V, F, operators=ops)
    mesh = PreparedMesh(ops=ops, wks=w, features=feats, solver=solver, options=opts, hash="", cache_hit=False)
    torch.manual_seed(0)
    net = JacobianMLP(feats.shape[1], 18).eval()
    for p in net.parameters():
        p.data.normal_(0, 0.05)
    z = np.random.default_rng(1).standard_normal(18).astype(np.float32)
    modes = [InferenceOptions(), InferenceOptions(dtype="bfloat16")]
    if compile_modes:
        modes += [InferenceOptions(compile=True), InferenceOptions(dtype="bfloat16", compile=True)]
    rec["mlp_s"], rec["frame_s"], rec["max_dev"] = {}, {}, {}
    ref = None
    for mode in modes:
        name = mode.dtype + ("+compile" if mode.compile else "")
        pred = Predictor(net, mesh, mode)
        X = pred.predict(z)  # warm-up (compiles when asked)
        ref = X if ref is None else ref
        rec["max_dev"][name] = float(np.abs(X - ref).max() / bbox_diagonal(V))
        rec["mlp_s"][name] = _best_of(lambda: pred.matrices(z), repeat)
        rec["frame_s"][name] = _best_of(lambda: pred.predict(z), repeat)
    rec["arap_pre_s"], rec["arap_solve_s"] = _arap_seconds(V, F, _handles(V), arap_iterations)
    rec["arap_iterations"] = arap_iterations
    return rec


def format_record(rec: dict) -> str:
    """Human-readable lines for one size, with ratios."""
    ms = lambda s: f"{1000 * s:8.2f} ms"  # noqa: E731
    out = [f"== critter {rec['faces']} triangles, {rec['vertices']} vertices ({rec['threads']} threads)",
           f"  preprocessing: operators {ms(rec['operators_s'])}, WKS {ms(rec['wks_s'])}"]
    lu = rec["solve_s"].get("superlu")
    for be, s in rec["solve_s"].items():
        ratio = f"  {lu / s:5.1f}x faster than superlu" if lu and be != "superlu" else ""
        out.append(f"  {be:9s} factor {ms(rec['factor_s'][be])}   solve(3 rhs) {ms(s)}{ratio}")
    arap = rec["arap_solve_s"]
    target = TARGET_MS.get(rec["target_faces"])
    for name, s in rec["frame_s"].items():
        tgt = f"  target {target:.0f} ms: {'met' if 1000 * s <= target else 'MISSED'}" if target else ""
        out.append(f"  frame {name:17s} MLP {ms(rec['mlp_s'][name])}  whole {ms(s)} ({1 / s:6.1f} Hz)  "
                   f"{arap / s:6.1f}x faster than ARAP x{rec['arap_iterations']}  "
                   f"dev {rec['max_dev'][name]:.1e} diag{tgt}")
    out.append(f"  libigl ARAP: precompute {ms(rec['arap_pre_s'])}, {rec['arap_iterations']} iterations {ms(arap)}")
    return "\n".join(out)


def run(sizes=SIZES, wks: bool = True, compile_modes: bool = False, repeat: int = 10, json_path=None,
        echo=print) -> list[dict]:
    """Benchmark every size, printing as it goes; optionally write all records as JSON."""
    from .atomic import write_bytes_atomic
    from .runtime import tune_malloc

    tuned = tune_malloc()
    echo(f"glibc malloc tuned for the frame loop: {tuned}; backends: {', '.join(available_backends())}")
    records = []
    for n in sizes:
        rec = bench_size(n, wks=wks, compile_modes=compile_modes, repeat=repeat)
        records.append(rec)
        echo(format_record(rec))
    if json_path:
        write_bytes_atomic(json_path, json.dumps(records, indent=1).encode())
    return records

