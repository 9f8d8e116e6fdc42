"""Algorithm 2 as one call: operators, features and factorization, cached on disk."""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from .cache import cache_key, cached
from .errors import OptionsError
from .features import FeatureOptions, centroid_features, vertex_wks
from .factorization import require_backend
from .mesh import mesh_hash
from .operators import MeshOperators
from .options import options_from_dict
from .poisson import PoissonSolver


@dataclass
class PreparedMesh:
    """A mesh ready for inference and training.

    Attributes
    ----------
    ops : MeshOperators
    wks : (n, wks_dim) float64
        Vertex wave-kernel signature.
    features : (m, 6 + wks_dim) float32
        Centroid features ``c_i``.
    solver : PoissonSolver
    options : FeatureOptions
    hash : str
        :func:`njf.mesh.mesh_hash` of ``(V, F)``.
    cache_hit : bool
        Whether operators and WKS came from the on-disk cache.
    cache_error : str or None
        Why freshly computed operators and WKS could not be stored in the cache (one line), if so.
    timings : dict of str to float
        Seconds spent in each preprocessing stage.
    """

    ops: MeshOperators
    wks: np.ndarray
    features: np.ndarray
    solver: PoissonSolver
    options: FeatureOptions
    hash: str
    cache_hit: bool
    timings: dict = field(default_factory=dict)
    cache_error: str | None = None

    @property
    def cache_note(self) -> str | None:
        """One line for the user when the preprocessing could not be stored in the cache, else ``None``."""
        if self.cache_error is None:
            return None
        return f"not cached, so the next open computes it again: {self.cache_error}"

    @property
    def V(self) -> np.ndarray:
        return self.ops.V

    @property
    def F(self) -> np.ndarray:
        return self.ops.F


def prepare(V: np.ndarray, F: np.ndarray, options: FeatureOptions | None = None, backend: str = "auto",
            cache_dir=None, progress=None) -> PreparedMesh:
    """Preprocess a validated mesh (Algorithm 2).

    Parameters
    ----------
    V : (n, 3) float array
    F : (m, 3) int array
        Validated (see :func:`njf.mesh.load_checked`).
    options : FeatureOptions or dict, optional
        Feature settings (a dict is checked as :func:`njf.options.options_from_dict` checks it: unknown keys are
        refused with the valid ones listed).
    backend : str
        Poisson factorization backend (see :class:`njf.PoissonSolver`).
    cache_dir : path, None or False
        See :func:`njf.cache.cached`.
    progress : callable(str), optional
        Called with the name of each stage as it starts (the viewer shows it).

    Returns
    -------
    PreparedMesh
    """
    if isinstance(options, Mapping):
        options = options_from_dict(FeatureOptions, options, "feature options")
    elif options is None:
        options = FeatureOptions()
    elif not isinstance(options, FeatureOptions):
        raise OptionsError(f"prepare: options must be FeatureOptions or a dict, got {type(options).__name__}")
    require_backend(backend)  # before the preparation, not after it
    say = progress or (lambda stage: None)
    h = mesh_hash(V, F)
    timings = {}

    def build():
        t = time.perf_counter()
        say("operators")
        ops = MeshOperators.build(V, F)
        timings["operators"] = time.perf_counter() - t
        t = time.perf_counter()
        say("wave-kernel signature")
        wks = vertex_wks(ops, options)
        timings["wks"] = time.perf_counter() - t
        return {**ops.to_arrays(), "wks": wks}

    t = time.perf_counter()
    errors = []
    arrays, hit = cached(cache_key("prepared", h, dataclasses.asdict(options)), build, cache_dir, errors.append)
    if hit:
        timings["cache_read"] = time.perf_counter() - t
    ops = MeshOperators.from_arrays(V, F, arrays)
    wks = arrays["wks"]
    t = time.perf_counter()
    say("factorization")
    solver = PoissonSolver(V, F, backend=backend, operators=ops)
    timings["factorization"] = time.perf_counter() - t
    return PreparedMesh(ops=ops, wks=wks, features=centroid_features(ops, wks), solver=solver, options=options,
                        hash=h, cache_hit=hit, timings=timings, cache_error=errors[0] if errors else None)
