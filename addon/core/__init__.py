"""Lapis numerical core: plain numpy, no bpy.

One algorithm per module: :mod:`.topology` (connectivity), :mod:`.laplace`
(Laplacians, cotan weights, vertex areas), :mod:`.curvature`,
:mod:`.smoothing`, :mod:`.enhancement`, :mod:`.quality` (flipped
triangles), :mod:`.colormap` (value → colour).
"""

from .topology import MeshTopology
from .curvature import (
    curvature,
    gaussian_curvature,
    mean_curvature,
    principal_curvatures,
    uniform_mean_curvature,
)
from .smoothing import smooth, smooth_cotan, smooth_uniform
from .enhancement import enhance
from .quality import count_flipped_triangles

__all__ = [
    "MeshTopology",
    "curvature",
    "gaussian_curvature",
    "mean_curvature",
    "principal_curvatures",
    "uniform_mean_curvature",
    "smooth",
    "smooth_cotan",
    "smooth_uniform",
    "enhance",
    "count_flipped_triangles",
]
