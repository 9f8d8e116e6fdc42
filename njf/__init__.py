"""NJF: Neural Jacobian Fields (Aigerman et al., SIGGRAPH 2022) on numpy/scipy/torch/libigl.

The library never imports polyscope; the viewer in ``app/`` is a thin layer over it.
Heavy pieces (torch models) are imported on first use, so ``import njf`` is quick.
"""
from __future__ import annotations

from .errors import MeshError, ModelFileError, NJFError, OptionsError
from .features import FeatureOptions
from .operators import MeshOperators
from .poisson import PoissonSolver
from .preprocess import PreparedMesh, prepare

__all__ = ["NJFError", "MeshError", "ModelFileError", "OptionsError", "FeatureOptions", "MeshOperators",
           "PoissonSolver", "PreparedMesh", "prepare"]
__version__ = "0.1.0"
