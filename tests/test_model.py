"""The MLP, PointNet, NJF module and the live predictor."""
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from njf.errors import NJFError
from njf.features import FeatureOptions
from njf import inference
from njf.inference import InferenceOptions, Predictor, outside_compilation
from njf.model import NJF, GlobalMLP, JacobianMLP, PointNetEncoder, group_norm_rows, restrict
from njf.preprocess import prepare
from njf.runtime import cpu_flags, native_bf16, usable_cores
from tests.conftest import shared_mesh, time_limit

FEATS = FeatureOptions(wks_dim=16, n_eigen=24)


@pytest.fixture(scope="module")
def critter_mesh():
    """The coarse procedural critter: for tests that need no shared mesh."""
    from njf.shapes import critter

    return prepare(*critter("coarse"), FEATS, cache_dir=False)


@pytest.fixture(scope="module")
def spot():
    V, F = shared_mesh("deform/common-3d-test-models/spot.obj")
    return prepare(V, F, FEATS, cache_dir=False)


def random_net(feature_dim, z_dim, seed=0, scale=0.05):
    torch.manual_seed(seed)
    net = JacobianMLP(feature_dim, z_dim)
    for p in net.parameters():
        p.data.normal_(0, scale)
    return net


def centered(X, m):
    return X - (m @ X) / m.sum()


def test_untrained_model_predicts_the_identity(spot):
    """Zero-initialized last layer: P_i = I, so R_i = B_i and the solve returns the rest shape."""
    model = NJF(JacobianMLP(spot.features.shape[1], 6)).double()
    X, R = model(spot, torch.zeros(2, 6, dtype=torch.float64))
    np.testing.assert_allclose(R[0].detach().numpy(), spot.ops.frames, atol=1e-12)
    np.testing.assert_allclose(X[1].detach().numpy(), centered(spot.V, spot.ops.masses), atol=1e-9)


def test_split_first_layer_equals_concatenated_input(spot):
    net = random_net(spot.features.shape[1], 5).double()
    z = torch.randn(3, 5, dtype=torch.float64)
    c = torch.as_tensor(spot.features[:500], dtype=torch.float64)
    P = net(z, c)
    h = net.first(torch.cat([z[:, None].expand(-1, 500, -1), c[None].expand(3, -1, -1)], -1)).reshape(-1, 128)
    for norm, lin in zip(net.norms, [*net.hidden_layers, net.last]):
        h = lin(torch.relu(norm(h)))
    np.testing.assert_allclose(P.detach().numpy(), (h.reshape(3, 500, 3, 3) + torch.eye(3)).detach().numpy(),
                               atol=1e-12)


def test_row_group_norm_equals_torch_group_norm():
    """The MLP's layer-norm form of GroupNorm: same values and same gradients (input, weight, bias)."""
    torch.manual_seed(3)
    norm = torch.nn.GroupNorm(4, 32).double()
    norm.weight.data.normal_(1.0, 0.5)
    norm.bias.data.normal_(0.0, 0.5)
    h = (torch.randn(200, 32, dtype=torch.float64) * torch.linspace(0.1, 5.0, 32, dtype=torch.float64)).requires_grad_()
    upstream = torch.randn(200, 32, dtype=torch.float64)
    results = []
    for f in (norm, lambda x: group_norm_rows(x, norm)):
        y = f(h)
        grads = torch.autograd.grad((y * upstream).sum(), (h, norm.weight, norm.bias))
        results.append([y, *grads])
    for a, b in zip(*results):
        assert a.abs().max() > 0.1
        np.testing.assert_allclose(b.detach().numpy(), a.detach().numpy(), atol=1e-12)


def test_mlp_is_per_triangle(spot):
    """The prediction of a triangle does not depend on the other triangles (triangulation agnosticism)."""
    net = random_net(spot.features.shape[1], 4)
    z = torch.randn(1, 4)
    c = torch.as_tensor(spot.features)
    full = net(z, c)
    perm = torch.randperm(len(c))[:300]
    np.testing.assert_allclose(net(z, c[perm]).detach().numpy(), full[:, perm].detach().numpy(), atol=1e-6)


def test_restriction(spot):
    P = torch.randn(2, spot.ops.n_faces, 3, 3, dtype=torch.float64)
    B = torch.as_tensor(spot.ops.frames)
    R = restrict(P, B)
    np.testing.assert_allclose(R[1, 7].numpy(), P[1, 7].numpy() @ spot.ops.frames[7])


@pytest.mark.parametrize("opts,tol", [(InferenceOptions(), 1e-6), (InferenceOptions(chunk=777), 1e-6),
                                      (InferenceOptions(dtype="bfloat16"), 5e-3),
                                      (InferenceOptions(compile=True, chunk=2048), 1e-5)])
def test_predictor_matches_the_model(spot, opts, tol):
    """The live path (split layer, folded identity, skipped restriction, chunks) = NJF.forward."""
    net = random_net(spot.features.shape[1], 18)
    z = torch.randn(18)
    X, _ = NJF(net).double()(spot, z[None].double())
    pred = Predictor(net.float(), spot, opts)
    Y = pred.predict(z.numpy())
    diag = np.linalg.norm(spot.V.max(0) - spot.V.min(0))
    assert np.abs(Y - X[0].detach().numpy()).max() <= tol * diag
    assert set(pred.timings) == {"mlp", "solve", "total"}
    for n in (5, 19):  # too short or too long
        with pytest.raises(NJFError, match=f"^the model expects a code of length 18, got {n}$"):
            pred.predict(np.zeros(n))


def test_compiled_predictors_of_other_models_predict_their_own_maps(critter_mesh):
    """Unfrozen, the float32 graph takes the weights as inputs, and Dynamo reused one graph for every model (torch's
    counters showed one unique graph for three): each compiled predictor must still give its own model's map."""
    z = np.random.default_rng(0).standard_normal(3).astype(np.float32)
    maps = []
    for seed in (0, 1):
        net = random_net(critter_mesh.features.shape[1], 3, seed=seed, scale=0.1)
        compiled = Predictor(net, critter_mesh, InferenceOptions(compile=True))
        assert compiled.compiled
        eager = Predictor(net, critter_mesh, InferenceOptions()).predict(z)
        np.testing.assert_allclose(compiled.predict(z), eager, atol=1e-7)
        maps.append(eager)
    assert np.abs(maps[0] - maps[1]).max() > 1e-3  # two models, two maps


def test_only_bf16_compiles_with_weight_freezing():
    """Freezing made each float32 weight MKL's packed linear (whole frames 13-17% longer) and kept Inductor from its
    graph cache (a fresh process compiled for about 1 s longer). bf16 keeps it, for oneDNN's prepacked weights."""
    import torch._inductor.config as inductor_config

    assert not inductor_config.freezing
    with inference._freezing(torch.float32):
        assert not inductor_config.freezing
    with inference._freezing(torch.bfloat16):
        assert inductor_config.freezing
    assert not inductor_config.freezing


@pytest.mark.parametrize("m, chunk, rows, calls", [
    (100_152, 4096, 4032, 25),  # the docstring's example: padded to 100,800, not 102,400
    (4096, 4096, 4096, 1), (4097, 4096, 2112, 2), (1000, 777, 512, 2), (130, 64, 64, 3),
    (50, 4096, 50, 1),  # fewer triangles than one 64-row step: one chunk of exactly the mesh
])
def test_rows_go_through_evenly_sized_chunks_of_one_shape(m, chunk, rows, calls):
    """As many chunks as ``chunk`` asks for, evened out to a multiple of 64 rows (at most the mesh's), the last
    padded: every call of the chunk network sees one shape."""
    from types import SimpleNamespace

    features = np.random.default_rng(0).standard_normal((m, 6)).astype(np.float32)
    net = random_net(6, 3)
    pred = Predictor(net, SimpleNamespace(ops=SimpleNamespace(n_faces=m), features=features),
                     InferenceOptions(chunk=chunk))
    shapes, forward, check = [], pred._run, m <= 4097  # the large mesh: the shapes only

    def recorded(h0, zb):
        shapes.append(tuple(h0.shape))
        return forward(h0, zb) if check else torch.zeros(len(h0), 9)

    pred._run = recorded
    z = np.array([0.3, -0.2, 0.5], dtype=np.float32)
    P = pred.matrices(z)
    assert shapes == [(rows, net.hidden)] * calls
    if check:  # and every row is the model's, the padded chunk's too
        with torch.no_grad():
            want = net(torch.as_tensor(z)[None], torch.as_tensor(features))[0].transpose(1, 2).numpy()
        np.testing.assert_allclose(P, want, atol=1e-5)


@pytest.mark.parametrize("bad", [-np.inf, np.inf, np.nan])
def test_a_prediction_with_one_entry_not_finite_is_refused(bad):
    """Each of -inf alone, +inf alone and NaN: the two reductions (max and min) see every one."""
    X = np.zeros((4, 3))
    assert inference.finite_prediction(X) is X
    X[2, 1] = bad
    with pytest.raises(NJFError, match="^the prediction is not finite: the code is far outside what the model"):
        inference.finite_prediction(X)


def test_predictor_refuses_other_models_and_dtypes(critter_mesh):
    with pytest.raises(NJFError, match="^the live predictor needs a per-triangle JacobianMLP model$"):
        Predictor(GlobalMLP(3, critter_mesh.ops.n_faces), critter_mesh)
    with pytest.raises(NJFError, match="^inference dtype must be float32 or bfloat16, got 'float16'$"):
        Predictor(random_net(critter_mesh.features.shape[1], 3), critter_mesh, InferenceOptions(dtype="float16"))
    # A model for other features ended in torch's "mat1 and mat2 shapes cannot be multiplied (...)"
    with pytest.raises(NJFError, match=f"^the model expects 10 features per triangle, the mesh was prepared with "
                                       f"{critter_mesh.features.shape[1]}$"):
        Predictor(random_net(10, 3), critter_mesh)


@pytest.mark.parametrize("values, message", [
    ({"chunk": 0}, r"^inference chunk must be an integer from 1 to 16,777,216, got 0$"),
    ({"chunk": -3}, r"^inference chunk must be an integer from 1 to 16,777,216, got -3$"),
    ({"chunk": "a"}, r"^inference chunk must be an integer from 1 to 16,777,216, got 'a'$"),
    ({"chunk": 2.5}, r"^inference chunk must be an integer"),
    ({"compile": 1}, r"^inference option 'compile' must be true or false, got 1$"),
    ({"background": "yes"}, r"^inference option 'background' must be true or false, got 'yes'$"),
])
def test_inference_options_are_checked_when_made(values, message):
    """``chunk=0`` and ``-3`` were clamped to 1 without a word and ``chunk='a'`` ended in a TypeError inside the
    predictor; the dtype was the only setting checked, and only by the predictor."""
    with pytest.raises(NJFError, match=message):
        InferenceOptions(**values)
    assert InferenceOptions(chunk=1).chunk == 1


def test_global_mlp_checks_its_layers_and_codes_as_the_jacobian_mlp_does():
    """GlobalMLP(n_layers=1) was built and then failed in every call with "mat1 and mat2 shapes cannot be
    multiplied"; a code of the wrong length was torch's RuntimeError where JacobianMLP says what it expects."""
    with pytest.raises(NJFError, match=r"^GlobalMLP needs at least 2 layers$"):
        GlobalMLP(6, 10, n_layers=1)
    with pytest.raises(NJFError, match=r"^JacobianMLP needs at least 2 layers$"):
        JacobianMLP(6, 10, n_layers=1)
    net = GlobalMLP(6, 10)
    with pytest.raises(NJFError, match=r"^the model expects codes of shape \(B, 6\), got \(1, 5\)$"):
        net(torch.zeros(1, 5), torch.zeros(10, 3))
    with pytest.raises(NJFError, match=r"^the model expects codes of shape \(B, 6\), got \(6,\)$"):
        net(torch.zeros(6), torch.zeros(10, 3))
    assert net(torch.zeros(2, 6), torch.zeros(10, 3)).shape == (2, 10, 3, 3)


def test_prepare_takes_feature_settings_as_a_dict_and_checks_them():
    """``prepare(V, F, options={...})`` ended in asdict()'s TypeError; a dict is now read as FeatureOptions, its
    unknown keys refused with the valid ones listed."""
    from njf.shapes import sphere

    V, F = sphere(2)
    assert prepare(V, F, {"wks_dim": 4, "n_eigen": 8}, cache_dir=False).features.shape[1] == 10
    with pytest.raises(NJFError, match=r"^feature options: unknown option\(s\) 'wks'; valid options are n_eigen, "
                                       r"wks_dim, wks_variance$"):
        prepare(V, F, {"wks": 4}, cache_dir=False)
    with pytest.raises(NJFError, match=r"^prepare: options must be FeatureOptions or a dict, got int$"):
        prepare(V, F, 4, cache_dir=False)


def test_predictor_refuses_codes_that_are_not_finite(critter_mesh):
    """A code beyond float32, or one so large that the network overflows, is an error, never a NaN mesh."""
    net = random_net(critter_mesh.features.shape[1], 18).float()
    with torch.no_grad():
        net.first.weight[:, :18] = 1.0  # every unit sums the whole code
    pred = Predictor(net, critter_mesh, InferenceOptions())
    for z in (np.full(18, np.nan), np.r_[np.zeros(17), 1e39]):
        with pytest.raises(NJFError, match="not finite in float32"):
            pred.predict(z)
    with pytest.raises(NJFError, match="the prediction is not finite"):
        pred.predict(np.full(18, 3e38))  # finite in float32; the first layer's sums overflow
    assert np.isfinite(pred.predict(np.zeros(18))).all()  # and the predictor still works


def test_frames_and_model_calls_keep_clear_of_a_compilation_in_another_thread(critter_mesh):
    """While torch.fx traces (inside every Inductor compilation) it patches nn.Module.__call__ for the whole
    process and compiled functions refuse to run; a frame through a module then failed ("module is not
    installed as a submodule"). Beside a compilation the frames take the eager forward; other model calls wait."""
    mesh = critter_mesh
    net = random_net(mesh.features.shape[1], 18)
    z = np.random.default_rng(1).standard_normal(18)
    pred = Predictor(net, mesh, InferenceOptions())
    ref = pred.predict(z)
    inside, release = threading.Event(), threading.Event()

    class Slow(torch.nn.Module):
        def forward(self, x):
            inside.set()
            release.wait(30)
            return x + 1

    def compilation():  # as a Predictor's compilation runs: holding the gate, tracing with torch.fx
        with inference._GATE.compiling():
            torch.fx.symbolic_trace(Slow())

    def compiled(*args):
        raise AssertionError("a compiled function ran during a compilation")

    tracer = threading.Thread(target=compilation)
    tracer.start()
    try:
        assert inside.wait(30)
        np.testing.assert_array_equal(pred.predict(z), ref)  # the eager forward works under the tracer's patch
        pred._run = compiled  # as if this predictor had compiled earlier: still eager while another compiles
        np.testing.assert_array_equal(pred.predict(z), ref)
        entered = threading.Event()

        def model_call():
            with outside_compilation():
                entered.set()

        caller = threading.Thread(target=model_call)
        caller.start()
        assert not entered.wait(0.5)  # waits for the compilation
    finally:
        release.set()
        tracer.join(30)
    assert entered.wait(30)
    caller.join(30)
    with pytest.raises(AssertionError, match="a compiled function ran"):  # and after it, the compiled one again
        pred.predict(z)


def test_the_compile_gate_holds_only_what_it_took():
    """A frame beside a compilation takes nothing, so the next compilation starts at once (counted as a call in
    flight, or released without having been taken, it left the gate unbalanced and the next compilation waited
    forever); and a compilation waits for the calls in flight. A fresh gate: a broken one cannot stall other tests."""
    gate = inference._CompileGate()
    with time_limit(10):
        with gate.compiling():
            with gate.calls(wait=False) as free:
                assert free is False
        with gate.calls(wait=False) as free:
            assert free is True
        with gate.compiling():
            pass
    order = []

    def compilation():
        with gate.compiling():
            order.append("compiled")

    with gate.calls():
        compiler = threading.Thread(target=compilation, daemon=True)
        compiler.start()
        compiler.join(0.3)
        order.append("call ended")
    compiler.join(10)
    assert order == ["call ended", "compiled"]


@pytest.mark.parametrize("limit, raised", [(8, 256), (1000, 1000)])
def test_compiling_predictors_raise_dynamos_recompile_limit(critter_mesh, monkeypatch, limit, raised):
    """Dynamo guards on the module instance, so every compiled Predictor is a new graph; past the default limit
    (8) the next ones silently ran eager. The limit is raised to 256 before compiling, never lowered."""
    import torch._dynamo as dynamo

    seen = []

    def compile_(module, **kwargs):  # instead of compiling: what the limit is when torch.compile is called
        seen.append(dynamo.config.recompile_limit)
        return lambda *args: module.forward(*args)

    monkeypatch.setattr(torch, "compile", compile_)
    net = random_net(critter_mesh.features.shape[1], 3)
    # torch's own patch, which restores the limit after: pytest 9.2's monkeypatch deleted the config entry on undo,
    # and every later compiling Predictor failed ("recompile_limit does not exist")
    with dynamo.config.patch(recompile_limit=limit):
        for _ in range(2):
            assert Predictor(net, critter_mesh, InferenceOptions(compile=True)).compiled
        assert seen == [raised, raised] and dynamo.config.recompile_limit == raised


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the CPU's flags from /proc/cpuinfo")
def test_fastest_options_pick_bf16_only_on_cpus_with_bf16_instructions():
    """oneDNN reports bf16 "supported" on any AVX-512 CPU (emulated, 3.5x slower than fp32 on a Xeon
    without bf16 instructions); the live path must take bf16 only where the instructions exist."""
    native = bool(cpu_flags() & {"avx512_bf16", "amx_bf16"})
    assert native_bf16("cpu") is native
    assert Predictor.fastest_options() == InferenceOptions(dtype="bfloat16" if native else "float32", compile=True)


def test_usable_cores_are_the_affinity_not_the_machines_count(monkeypatch):
    """The viewer's threads and ``generate --jobs`` follow the cores this process may use: in a container limited
    to 2 of 64 cores, ``os.cpu_count()`` said 64 (the viewer then ran 63 torch threads on 2 cores)."""
    import os

    if hasattr(os, "sched_getaffinity"):
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 5})
        monkeypatch.setattr(os, "cpu_count", lambda: 64)
        assert usable_cores() == 2
        monkeypatch.delattr(os, "sched_getaffinity")
    monkeypatch.setattr(os, "cpu_count", lambda: 6)
    assert usable_cores() == 6  # where the OS has no affinity
    monkeypatch.setattr(os, "cpu_count", lambda: None)
    assert usable_cores() == 1


def test_background_compilation_predicts_at_once_and_swaps_in_the_compiled_module(spot, monkeypatch):
    """``background=True``: frames run eager while another thread compiles, then the compiled module; every
    frame along the way is the same function (to the compiled path's tolerance). A failure keeps eager."""
    net = random_net(spot.features.shape[1], 18)
    z = np.random.default_rng(0).standard_normal(18).astype(np.float32)
    ref = Predictor(net, spot, InferenceOptions(chunk=2048)).predict(z)
    pred = Predictor(net, spot, InferenceOptions(compile=True, chunk=2048, background=True))
    diag = np.linalg.norm(spot.V.max(0) - spot.V.min(0))
    eager_frames = 0
    while pred.compiling:  # frames during the compilation, in this thread
        eager_frames += not pred.compiled
        assert np.abs(pred.predict(z) - ref).max() <= 1e-5 * diag
    assert pred.wait_compiled(300) and pred.compiled and pred.compile_error is None
    assert eager_frames > 0  # the predictor answered before it was compiled
    assert np.abs(pred.predict(z) - ref).max() <= 1e-5 * diag

    def broken(*a, **k):
        def fail(*a, **k):
            raise RuntimeError("no C++ compiler")
        return fail

    monkeypatch.setattr(torch, "compile", broken)
    pred = Predictor(net, spot, InferenceOptions(compile=True, chunk=2048, background=True))
    assert not pred.wait_compiled(60) and pred.compile_error == "no C++ compiler" and not pred.compiling
    np.testing.assert_array_equal(pred.predict(z), ref)


EXIT_DURING_COMPILATION = """
import atexit
import numpy as np, torch
from njf.features import FeatureOptions
from njf.inference import InferenceOptions, Predictor, compilations_running
from njf.model import JacobianMLP
from njf.preprocess import prepare
from njf.shapes import sphere
torch.set_num_threads(1)
mesh = prepare(*sphere(2), FeatureOptions(wks_dim=4, n_eigen=8), cache_dir=False)
pred = Predictor(JacobianMLP(mesh.features.shape[1], 3), mesh, InferenceOptions(compile=True, background=True))
atexit.register(lambda: print("at exit:", compilations_running(), pred.compiled, flush=True))
print("returning:", compilations_running(), flush=True)
"""


def test_the_interpreter_waits_for_a_background_compilation_at_exit():
    """A script that returns while its predictor compiles: the compilation finishes before the interpreter
    tears torch down. As a daemon thread it ran on into the teardown, and the process aborted ("terminate called
    without an active exception", exit status 134) in 1 of 4 such runs, 5 of 6 after a viewer's triangulation
    swap; the atexit line said "1 False" (still compiling)."""
    run = subprocess.run([sys.executable, "-c", EXIT_DURING_COMPILATION], capture_output=True, text=True,
                         timeout=600, cwd=Path(__file__).resolve().parents[1])
    assert run.returncode == 0, run.stderr[-2000:]
    returning, at_exit = run.stdout.split("\n")[:2]
    # Finished or failed (Inductor refuses new work once the interpreter shuts down: the thread then ends at once,
    # eager), but no longer running.
    assert returning == "returning: 1" and at_exit in ("at exit: 0 True", "at exit: 0 False")
    assert "terminate called" not in run.stderr


def test_pointnet_is_permutation_invariant():
    torch.manual_seed(0)
    enc = PointNetEncoder(22, code_dim=32).eval()
    pts = torch.randn(2, 1024, 22)
    z = enc(pts)
    assert z.shape == (2, 32)
    np.testing.assert_allclose(enc(pts[:, torch.randperm(1024)]).detach().numpy(), z.detach().numpy(), atol=1e-5)


def test_njf_with_encoder_end_to_end(spot):
    from njf.features import sample_surface
    enc = PointNetEncoder(spot.features.shape[1], code_dim=16)
    model = NJF(JacobianMLP(spot.features.shape[1], 16), enc).double()
    pts = torch.as_tensor(sample_surface(spot.ops, spot.wks, 1024), dtype=torch.float64)[None]
    X, R = model(spot, pts)
    assert X.shape == (1, spot.ops.n_vertices, 3) and R.shape == (1, spot.ops.n_faces, 3, 2)


def test_global_mlp_refuses_other_triangulations(spot):
    g = GlobalMLP(4, spot.ops.n_faces)
    assert g(torch.zeros(2, 4), torch.zeros(spot.ops.n_faces, 1)).shape == (2, spot.ops.n_faces, 3, 3)
    with pytest.raises(NJFError, match="trained on a mesh with"):
        g(torch.zeros(1, 4), torch.zeros(10, 1))


def test_training_steps_reduce_the_loss(spot):
    """A few Adam steps on one target reduce eq. (9) (the whole differentiable pipeline learns)."""
    from njf.losses import total_loss
    V = spot.V
    target = V * np.array([1.3, 0.8, 1.0])
    J_gt = torch.as_tensor(spot.solver.jacobians(target))[None]
    X_gt = torch.as_tensor(target)[None]
    torch.manual_seed(0)
    model = NJF(JacobianMLP(spot.features.shape[1], 2)).double()
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    z = torch.ones(1, 2, dtype=torch.float64)
    m, a = torch.as_tensor(spot.ops.masses), torch.as_tensor(spot.ops.areas)
    losses = []
    for _ in range(30):
        X, R = model(spot, z)
        loss, _ = total_loss(X, X_gt, R, J_gt, m, a)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.2 * losses[0]


@pytest.mark.parametrize("message, said", [("no C++ compiler", "no C++ compiler"),
                                            ("no\n   C++\tcompiler\n", "no C++ compiler"),  # one line
                                            ("x" * 400, "x" * 300), ("", "RuntimeError")],
                         ids=["message", "lines", "long", "empty"])
def test_compile_failure_falls_back_to_eager(spot, monkeypatch, message, said):
    net = random_net(spot.features.shape[1], 3)

    def broken(*a, **k):
        def fail(*a, **k):
            raise RuntimeError(message)
        return fail

    monkeypatch.setattr(torch, "compile", broken)
    pred = Predictor(net, spot, InferenceOptions(compile=True))
    assert pred.compile_error == said and not pred.compiled
    ref = Predictor(net, spot, InferenceOptions())
    np.testing.assert_array_equal(pred.predict(np.ones(3)), ref.predict(np.ones(3)))
