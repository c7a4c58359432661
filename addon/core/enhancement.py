"""Feature enhancement (geometric unsharp masking).

``x* = x_out + α (x_in - x_out)`` where ``x_out`` is the mesh after
``iterations`` smoothing iterations. ``x_in - x_out`` is the geometry's
high-frequency band; ``α > 1`` amplifies it, ``α = 1`` returns the input
exactly, ``α = 0`` returns the smoothed mesh. Vertices that smoothing does
not move (boundary, pinned by ``weights``) stay where they are.
"""

from __future__ import annotations

import numpy as np

from .clamped import smooth_clamped
from .laplace import check_finite
from .quality import FlipReference
from .smoothing import refuse_non_finite, smooth
from .topology import check_count

__all__ = ["enhance", "blend", "enhance_and_repair"]


def blend(V_in, V_out, alpha):
    """``V_out + α (V_in - V_out)``: (n,3) float64. ``α = 1`` returns ``V_in`` bit-exactly.

    Raises ``ValueError`` for a non-finite ``α`` or when the result would
    overflow to infinity or reach beyond :data:`~.laplace.MAX_COORDINATE` (1e60, what the core
    takes as input): never returns NaN, inf or a mesh it would refuse.
    """
    alpha = float(alpha)
    if not np.isfinite(alpha):
        raise ValueError(f"alpha must be a finite number, not {alpha}")
    if alpha == 1.0:
        return np.array(V_in, dtype=np.float64, copy=True)
    with np.errstate(over="ignore", invalid="ignore"):
        out = V_out + alpha * (V_in - V_out)
    refuse_non_finite(out, f"alpha {alpha:g} is too large", "use a smaller alpha")
    return out


def enhance(V, topology, method="COTAN", iterations=10, alpha=2.0, step=0.5, weights=None,
            progress=None):
    """Feature enhancement of ``V: (n,3) float64`` with smoothing ``method`` (``'UNIFORM'``/``'COTAN'``).

    Returns the enhanced positions ``(n,3) float64``. ``ValueError`` for
    non-finite input coordinates, a non-finite ``alpha`` or ``step``, or an
    ``alpha`` so large that the result would overflow.
    """
    V = check_finite(V, topology)
    if not np.isfinite(float(alpha)):
        raise ValueError(f"alpha must be a finite number, not {float(alpha)}")
    V_out = smooth(V, topology, method, iterations, step, weights, progress)
    return blend(V, V_out, float(alpha))


def enhance_and_repair(V, topology, rounds=2, method="COTAN", iterations=10, alpha=2.0, step=0.5,
                       repair_iterations=3, max_extra_repair=20, weights=None, progress=None, clamp_weights=False):
    """The exercise's Figure 7 workflow: ``rounds`` × (enhance, then uniform smoothing to repair).

    Each round enhances, then runs ``repair_iterations`` uniform smoothing
    iterations; while the enhancement has left triangles flipped with respect to the
    round's start it adds single uniform iterations, up to ``max_extra_repair``. A round
    that cannot be repaired is discarded and the loop stops.

    A triangle counts as left flipped by the enhancement when it is flipped after the repair
    but not after the same uniform iterations on the round's start alone: on irregular meshes
    (the bunny, scans) uniform smoothing itself turns a few slivers over, whatever α is, and
    those are no fold the enhancement made.

    Returns ``(V_out (n,3) float64, log)``: ``V_out`` a new array, also when no round is kept (the
    input's values then; the input itself is never modified). ``log`` is a list of dicts
    per attempted round: ``round`` (1-based), ``flipped_after_enhance``, ``repair_iterations``,
    ``flipped_after_repair`` (by the enhancement, as above), ``flipped_by_smoothing_alone``,
    ``kept`` (bool). ``clamp_weights``: the enhancement's Laplace–Beltrami smoothing clamps
    negative cotan weights to 0 (:mod:`.clamped`). ``progress(r, rounds)`` is called after
    each round ``r`` (1-based; a round discarded as unrepairable is the last one called).
    ``rounds``, ``repair_iterations`` and ``max_extra_repair`` are whole numbers ≥ 0
    (``ValueError`` for a negative one, ``TypeError`` for a fraction or a bool).
    """
    X = check_finite(V, topology)
    rounds = check_count(rounds, "rounds")
    repair_iterations = check_count(repair_iterations, "repair_iterations")
    max_extra_repair = check_count(max_extra_repair, "max_extra_repair")
    log = []
    for r in range(rounds):
        Y = blend(X, smooth_clamped(X, topology, method, iterations, step, weights, clamp_weights=clamp_weights),
                  alpha)  # = enhance(...), the weights clamped when asked
        start = FlipReference(X, topology)  # every check of this round compares with X
        flipped_enhanced = start.count_flipped_triangles(Y)
        Z = smooth(Y, topology, "UNIFORM", repair_iterations, step, weights)
        alone = smooth(X, topology, "UNIFORM", repair_iterations, step, weights)  # the repair without enhancing
        used = repair_iterations

        def left_flipped():
            flipped = start.flipped_triangles_of_result(Z)
            by_smoothing = start.flipped_triangles_of_result(alone)  # (counted even when none is left: the log says it)
            return int((flipped & ~by_smoothing).sum()), int(by_smoothing.sum())

        flipped, by_smoothing = left_flipped()
        while flipped and used < repair_iterations + max_extra_repair:
            Z = smooth(Z, topology, "UNIFORM", 1, step, weights)
            alone = smooth(alone, topology, "UNIFORM", 1, step, weights)
            used += 1
            flipped, by_smoothing = left_flipped()
        kept = flipped == 0
        log.append({"round": r + 1, "flipped_after_enhance": flipped_enhanced, "repair_iterations": used,
                    "flipped_after_repair": flipped, "flipped_by_smoothing_alone": by_smoothing, "kept": kept})
        if progress is not None:
            progress(r + 1, rounds)
        if not kept:
            break
        X = Z
    if not any(entry["kept"] for entry in log):
        X = X.copy()  # (check_finite's result can be the caller's own array)
    return X, log
