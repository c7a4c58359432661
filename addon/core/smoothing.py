"""Explicit Laplacian smoothing: uniform and Laplace–Beltrami (cotan-normalized).

One iteration is a Jacobi step: every vertex is updated from the previous
iteration's positions, never in place. Cotan weights are recomputed from the
current geometry at every iteration. Boundary, non-manifold and unused
vertices never move (``topology.fixed_vertices``; a :class:`~.manifold.RobustTopology` adds bow-ties).

``V: (n,3) float64`` positions; ``weights: (n,) float`` in [0, 1] scales
each vertex's step (1 moves fully, 0 pins; an Edit-Mode selection or a vertex
group; clipped to [0, 1], NaN or infinite weights refused: :func:`movable_weights`). Returns new positions ``(n,3) float64``; the input is not modified.
``ValueError`` for non-finite coordinates, a negative ``iterations``, a
non-finite ``step``, or a step so large that positions would overflow (or
pass 1e60, :data:`~.laplace.MAX_COORDINATE`, beyond which the core refuses input);
``TypeError`` for an ``iterations`` that is not a whole number (2.7, True).
"""

from __future__ import annotations

import numpy as np

from .laplace import (
    MAX_COORDINATE,
    Workspace,
    corner_table,
    cotan_plan,
    largest_magnitude,
    check_finite,
    check_topology,
    uniform_plan,
)
from .parallel import THREADS, part_slices
from .topology import check_count

__all__ = ["METHODS", "movable_weights", "smooth_uniform", "smooth_cotan", "smooth"]

#: Smoothing methods by their Blender enum identifiers.
METHODS = ("UNIFORM", "COTAN")


def movable_weights(topology, weights=None):
    """(n,) float64 per-vertex step factor: ``weights: (n,)`` real numbers clipped to [0,1], 0 on
    fixed vertices. ``ValueError`` for another length and for NaN or infinite weights (naming how
    many: a NaN is no weight, and was taken as 0 silently), ``TypeError`` for weights that are not
    real numbers (complex, strings, None)."""
    n = check_topology(topology).n_vertices
    if weights is None:
        w = np.ones(n)
    else:
        w = np.asarray(weights)
        if w.dtype.kind not in "biuf":
            raise TypeError(f"weights must be real numbers, not values of dtype {w.dtype}")
        w = np.asarray(w, dtype=np.float64).reshape(-1)
        if len(w) != n:
            raise ValueError(f"weights has {len(w)} entries for {n} vertices")
        finite = np.isfinite(w)
        if not finite.all():
            bad = int((~finite).sum())
            raise ValueError(f"{bad:,} {'weights are' if bad != 1 else 'weight is'} NaN or infinite; weights "
                             "must be numbers from 0 (pinned) to 1 (moves fully)")
        w = np.clip(w, 0.0, 1.0)
    return np.where(topology.fixed_vertices, 0.0, w)


def _check_parameters(iterations, step):
    """Validate ``iterations`` (a whole number ≥ 0, :func:`~.topology.check_count`) and ``step``
    (finite); return them as int and float."""
    iterations = check_count(iterations, "iterations")
    step = float(step)
    if not np.isfinite(step):
        raise ValueError(f"step must be a finite number, not {step}")
    return iterations, step


def _diverged(step, iterations):
    """The ``(what, advice)`` of :func:`refuse_non_finite` for smoothing with one ``step``."""
    return f"smoothing diverged (step {step:g}, {iterations} iterations)", "use a step between 0 and 1"


def _iterate(V, topology, iterations, step, weights, progress, direction_of):
    """Jacobi iterations ``x += step · w · direction_of(x)`` (see :func:`_iterate_steps`)."""
    iterations, step = _check_parameters(iterations, step)
    return _iterate_steps(V, topology, iterations, (step,), weights, progress, direction_of,
                          _diverged(step, iterations))


def _iterate_steps(V, topology, iterations, steps, weights, progress, direction_of, diverged):
    """Jacobi iterations; each applies ``x += s · w · direction_of(x)`` for every factor ``s`` of
    ``steps`` in turn, each from the previous positions (Taubin: ``(λ, μ)``).

    Positions are kept as ``X: (3,n)`` (one contiguous row per coordinate), and
    ``direction_of(X, workspace)`` returns a ``(3,n)`` direction; both reuse the workspace's
    arrays, so an iteration allocates almost nothing. ``diverged``: ``(what, advice)`` of the
    :func:`refuse_non_finite` message.
    """
    V = check_finite(V, topology)
    X = np.ascontiguousarray(V.T)  # a copy: the input is not modified
    w = movable_weights(topology, weights)
    moving = w > 0.0
    all_move = moving.all()
    factors = [s * w for s in steps]
    delta = np.zeros(len(w))  # stays 0 where a vertex does not move
    work = Workspace()
    with np.errstate(over="ignore", invalid="ignore"):
        for i in range(iterations):
            for factor in factors:
                L = direction_of(X, work)
                for c in range(3):
                    # Masked only when some vertices are pinned (a pinned vertex stays bit-exact).
                    np.multiply(factor, L[c], out=delta, where=True if all_move else moving)
                    X[c] += delta
            if progress is not None:
                progress(i + 1, iterations)
    X = np.ascontiguousarray(X.T)
    # Only reachable with factors far outside (0, 1]: refuse rather than return inf/NaN.
    refuse_non_finite(X, *diverged)
    return X


def refuse_non_finite(X, what, advice):
    """Raise ``ValueError`` "<what>: N vertices would get infinite coordinates; <advice>" if ``X (n,3)``
    is not finite everywhere, or "... coordinates beyond 1e60 ..." if it reaches beyond
    :data:`~.laplace.MAX_COORDINATE`, which :func:`~.laplace.check_finite` refuses as input (a
    result the core could not take again: ``smooth(step=1e10)`` returned 6e99). One pass when
    it is in range (the largest and smallest coordinate)."""
    largest = largest_magnitude(X)  # (NaN if any is NaN)
    if largest <= MAX_COORDINATE:
        return
    finite = np.isfinite(X).all(axis=1)
    bad = int((~finite).sum())
    if bad:
        raise ValueError(f"{what}: {bad:,} {'vertices' if bad != 1 else 'vertex'} would get infinite "
                         f"coordinates; {advice}")
    bad = int((np.abs(X) > MAX_COORDINATE).any(axis=1).sum())
    raise ValueError(f"{what}: {bad:,} {'vertices' if bad != 1 else 'vertex'} would get coordinates beyond "
                     f"1e{round(np.log10(MAX_COORDINATE))} (up to {largest:.3g}), more than Lapis computes with; "
                     f"{advice}")


def _iterate_uniform(V, topology, iterations, steps, weights, progress, diverged):
    """:func:`_iterate_steps` with the uniform Laplacian, each step done in one pass per chunk.

    ``x + s·w·((1/N)·Σ x_j - x)`` is computed as ``(1 - s·w)·x + (s·w/N)·Σ x_j`` on positions
    kept in plan order (:class:`~.gather.ConsecutivePlan`): each chunk gathers its neighbors,
    adds them and writes its vertices' new rows while they are in the CPU cache. The same
    numbers up to rounding in the last bits; a vertex with ``w = 0`` keeps its exact position.
    """
    V = check_finite(V, topology)
    plan = uniform_plan(topology)
    valence = topology.valence[plan.order]
    # No neighbor (a polygon made of one repeated vertex): L_U = 0, so it does not move.
    w = np.where(valence > 0, movable_weights(topology, weights)[plan.order], 0.0)
    of_neighbours = w / np.maximum(valence, 1)
    coefficients = [((1.0 - s * w)[:, None], (s * of_neighbours)[:, None]) for s in steps]
    parts = min(THREADS, len(part_slices(plan.n_items)))  # results do not depend on it
    X = plan.to_plan_order(V)
    Y = np.empty_like(X)
    with np.errstate(over="ignore", invalid="ignore"):
        for i in range(iterations):
            for own, of_sum in coefficients:
                plan.blend(X, own, of_sum, out=Y, parts=parts)
                X, Y = Y, X
            if progress is not None:
                progress(i + 1, iterations)
    X = plan.from_plan_order(X, out=Y)
    refuse_non_finite(X, *diverged)
    return X


def _iterate_cotan(V, topology, iterations, steps, weights, progress, diverged):
    """:func:`_iterate_steps` with ``L̄_B`` (:func:`~.laplace.cotan_direction_pull`'s direction),
    each vertex updated as soon as its sums are gathered.

    Positions are kept in the :class:`~.laplace.CotanPlan`'s plan order: every chunk of the
    gather owns consecutive vertices, and ``x += s·w·S/W`` is applied to them while their sums
    ``S, W`` are in the CPU cache (the sums need only the per-corner table, made from the
    previous positions before any vertex moves: still Jacobi). The same bits as
    :func:`_iterate_steps`; 0 where ``W ≤ 0``, and a vertex with ``w = 0`` keeps its exact position.
    """
    V = check_finite(V, topology)
    cotan = cotan_plan(topology)
    X = cotan.to_plan_order(V)
    w = movable_weights(topology, weights)[cotan.order]
    factors = [s * w for s in steps]
    moving = w > 0.0
    all_move = bool(moving.all())
    parts = len(part_slices(topology.n_triangles))
    work = Workspace()

    def update(factor):
        def apply(owners, sums):  # sums: (4,k) of owners (consecutive: a slice)
            S, W = sums[:3], sums[3]
            ok = W > 0.0
            if ok.all():
                np.divide(S, W, out=S)
            else:
                np.divide(S, np.where(ok, W, 1.0), out=S)
                S[:, ~ok] = 0.0
            S *= factor[owners]
            if not all_move:
                S[:, ~moving[owners]] = 0.0  # (pinned: +0, not 0·inf)
            X[:, owners] += S
        return apply

    appliers = [update(factor) for factor in factors]
    with np.errstate(over="ignore", invalid="ignore"):
        for i in range(iterations):
            for apply in appliers:
                table, _, _ = corner_table(X, cotan.triangles, ("cotan",), work=work)
                cotan.plan.sums_by_row(table.reshape(4, -1), None, parts=parts, apply=apply)
            if progress is not None:
                progress(i + 1, iterations)
    X = cotan.from_plan_order(X)
    refuse_non_finite(X, *diverged)
    return X


def smooth_uniform(V, topology, iterations=10, step=0.5, weights=None, progress=None):
    """Uniform Laplacian smoothing: ``x' = x + λ L_U(v)``, ``iterations`` times.

    Moves vertices along the surface as well as across it (the result
    depends on the triangulation); it tends to regularize triangle shapes.
    ``V: (n,3)`` (not modified); returns the smoothed ``(n,3) float64``. All vertices move at
    once from the previous iteration's positions (Jacobi); ``topology.fixed_vertices`` never move
    (boundary, non-manifold and unused vertices; bow-ties too with a :class:`~.manifold.RobustTopology`,
    what the Blender layer builds). ``weights: (n,)`` in [0, 1], optional, scales
    each vertex's step (0 pins it). ``progress(i, iterations)`` is called after each iteration.
    """

    iterations, step = _check_parameters(iterations, step)
    return _iterate_uniform(V, topology, iterations, (step,), weights, progress, _diverged(step, iterations))


def smooth_cotan(V, topology, iterations=10, step=0.5, weights=None, progress=None):
    """Laplace–Beltrami smoothing: ``x' = x + λ L̄_B(v)`` with cotan-normalized weights.

    Moves vertices (almost) only along the surface normal, so the
    triangulation's shape is kept. Weights are recomputed every iteration;
    a vertex whose cotan weight sum is not positive does not move in that
    iteration.
    ``V: (n,3)`` (not modified); returns the smoothed ``(n,3) float64``. All vertices move at
    once from the previous iteration's positions (Jacobi); ``topology.fixed_vertices`` never move
    (boundary, non-manifold and unused vertices; bow-ties too with a :class:`~.manifold.RobustTopology`,
    what the Blender layer builds). ``weights: (n,)`` in [0, 1], optional, scales
    each vertex's step (0 pins it). ``progress(i, iterations)`` is called after each iteration.
    """

    iterations, step = _check_parameters(iterations, step)
    return _iterate_cotan(V, topology, iterations, (step,), weights, progress, _diverged(step, iterations))


def smooth(V, topology, method="UNIFORM", iterations=10, step=0.5, weights=None, progress=None):
    """Dispatch by Blender enum ``method`` in :data:`METHODS` (``'UNIFORM'``: :func:`smooth_uniform`,
    ``'COTAN'``: :func:`smooth_cotan`); ``V: (n,3)``, returns ``(n,3) float64``."""
    if method == "UNIFORM":
        return smooth_uniform(V, topology, iterations, step, weights, progress)
    if method == "COTAN":
        return smooth_cotan(V, topology, iterations, step, weights, progress)
    raise ValueError(f"method must be one of {METHODS}, not {method!r}")
