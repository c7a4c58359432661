"""Lapis numerical core: plain numpy, no bpy.

One algorithm per module: :mod:`.topology` (connectivity), :mod:`.fans` (the
corners around each vertex, in fan order), :mod:`.gather` (per-vertex sums by
gathering), :mod:`.laplace`
(Laplacians, cotan weights, vertex areas), :mod:`.curvature`,
:mod:`.smoothing` (explicit), :mod:`.taubin`, :mod:`.implicit_smoothing`,
:mod:`.enhancement`, :mod:`.quality` (flipped triangles), :mod:`.manifold`
(bow-ties, orientation, coincident vertices), :mod:`.clamped` (cotan
smoothing with clamped weights), :mod:`.colormap` (value → color),
:mod:`.value_export`, :mod:`.symmetry` (mirror partners, for Mesh Symmetry X),
:mod:`.primitives` (shapes with analytic curvature); and two helpers of the
kernels: :mod:`.parallel` (threads over parts of an array) and :mod:`.memory`
(reusing freed memory).
"""

from .topology import MeshTopology
from .manifold import RobustTopology
from .curvature import (
    FLOAT32_ROUNDING,
    curvature_by_kind,
    curvedness,
    shape_index,
    gaussian_curvature,
    mean_curvature,
    principal_curvatures,
    uniform_mean_curvature,
)
from .laplace import laplace_beltrami, uniform_laplacian
from .smoothing import smooth, smooth_cotan, smooth_uniform
from .enhancement import enhance, enhance_and_repair
from .implicit_smoothing import smooth_implicit
from .taubin import smooth_taubin
from .quality import count_flipped_triangles

__all__ = [
    "MeshTopology",
    "RobustTopology",
    "FLOAT32_ROUNDING",
    "curvature_by_kind",
    "curvedness",
    "shape_index",
    "gaussian_curvature",
    "mean_curvature",
    "principal_curvatures",
    "uniform_mean_curvature",
    "laplace_beltrami",
    "uniform_laplacian",
    "smooth",
    "smooth_cotan",
    "smooth_uniform",
    "enhance",
    "enhance_and_repair",
    "smooth_implicit",
    "smooth_taubin",
    "count_flipped_triangles",
]
