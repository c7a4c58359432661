"""Feature enhancement (geometric unsharp masking).

``x* = x_out + α (x_in - x_out)`` where ``x_out`` is the mesh after
``iterations`` smoothing iterations. ``x_in - x_out`` is the geometry's
high-frequency band; ``α > 1`` amplifies it, ``α = 1`` returns the input
exactly, ``α = 0`` returns the smoothed mesh. Vertices that smoothing does
not move (boundary, pinned by ``weights``) stay where they are.
"""

from __future__ import annotations

import numpy as np

from .laplace import check_finite
from .smoothing import smooth

__all__ = ["enhance", "blend"]


def blend(V_in, V_out, alpha):
    """``V_out + α (V_in - V_out)``: (n,3) float64. ``α = 1`` returns ``V_in`` bit-exactly.

    Raises ``ValueError`` for a non-finite ``α`` or when the result would
    overflow to infinity (never returns NaN or inf).
    """
    alpha = float(alpha)
    if not np.isfinite(alpha):
        raise ValueError(f"alpha must be a finite number, not {alpha}")
    if alpha == 1.0:
        return np.array(V_in, dtype=np.float64, copy=True)
    with np.errstate(over="ignore", invalid="ignore"):
        out = V_out + alpha * (V_in - V_out)
    if not np.isfinite(out).all():
        bad = int((~np.isfinite(out).all(axis=1)).sum())
        raise ValueError(
            f"alpha {alpha:g} is too large: {bad:,} {'vertices' if bad != 1 else 'vertex'} "
            "would get infinite coordinates; use a smaller alpha"
        )
    return out


def enhance(V, topology, method="COTAN", iterations=10, alpha=2.0, step=0.5, weights=None,
            progress=None):
    """Feature enhancement of ``V: (n,3) float64`` with smoothing ``method`` (``'UNIFORM'``/``'COTAN'``).

    Returns the enhanced positions ``(n,3) float64``. ``ValueError`` for
    non-finite input coordinates, a non-finite ``alpha`` or ``step``, or an
    ``alpha`` so large that the result would overflow.
    """
    V = check_finite(V)
    if not np.isfinite(float(alpha)):
        raise ValueError(f"alpha must be a finite number, not {float(alpha)}")
    V_out = smooth(V, topology, method, iterations, step, weights, progress)
    return blend(V, V_out, float(alpha))
