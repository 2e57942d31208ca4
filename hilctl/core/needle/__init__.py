"""The controller's needle model, Rayleigh–Ritz (paper Eq 6–19, spec §2).

- :mod:`.basis`: the shape functions (the cantilever eigenmodes) and EI;
- :mod:`.cut_path`: the tissue cut path u_t(z);
- :mod:`.model`: the linear system at a depth, its forward and reverse solves;
- :mod:`.insertion`: a quasi-static insertion under a force profile;
- :mod:`.kernels`: the compiled per-cycle kernels.

All lengths are mm, forces N, stiffness per length N/mm², flexural rigidity N·mm².
"""

from hilctl.core.needle.basis import (
    CLAMPED_FREE_ROOTS_APPROX,
    CantileverBasis,
    FloatArray,
    clamped_free_roots,
    flexural_rigidity_n_mm2,
)
from hilctl.core.needle.cut_path import CutPath
from hilctl.core.needle.insertion import (
    ForceProfile,
    Insertion,
    depth_grid,
    insert,
    insert_from_in_parts,
)
from hilctl.core.needle.model import NeedleParams, RitzModel, StepSystem

__all__ = [
    "CLAMPED_FREE_ROOTS_APPROX",
    "CantileverBasis",
    "CutPath",
    "FloatArray",
    "ForceProfile",
    "Insertion",
    "NeedleParams",
    "RitzModel",
    "StepSystem",
    "clamped_free_roots",
    "depth_grid",
    "flexural_rigidity_n_mm2",
    "insert",
    "insert_from_in_parts",
]
