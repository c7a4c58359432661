"""Taubin λ|μ smoothing: a low-pass filter that does not shrink the mesh.

Taubin (1995), "A signal processing approach to fair surface design".
Each iteration is two Jacobi steps on the same Laplacian direction ``D``::

    x ← x + λ w D(x)        (λ > 0: smooth, shrinks like plain smoothing)
    x ← x + μ w D(x)        (μ < −λ < 0: inflate, undoes the shrinkage)

``w`` is the per-vertex weight (see below). For the uniform Laplacian
(``D = L_U``, eigenvalues ``k ∈ [0, 2]`` of ``I − W``) one iteration scales
the frequency-``k`` component of the geometry by ``f(k) = (1 − λk)(1 − μk)``:
``f(0) = 1`` (the mean, i.e. the overall shape and size, is untouched),
``f(k_PB) = 1`` at the *pass-band* frequency ``k_PB = 1/λ + 1/μ > 0``, so
frequencies below ``k_PB`` pass almost unchanged and those above are
attenuated; ``f(1/λ) = 0``. Hence ``μ = 1 / (k_PB − 1/λ)``; the defaults
``λ = 0.5``, ``k_PB = 0.1`` give ``μ = −1/1.9 ≈ −0.5263``.

Directions, weights and boundary follow :mod:`.smoothing` exactly:
``'UNIFORM'`` the uniform Laplacian ``L_U`` of SPEC 1.1 (polygon edges, the
uniform smoother's own iteration), ``'COTAN'`` the cotan-normalized ``L̄_B`` of
SPEC 2.2 (:func:`.laplace.cotan_direction_pull`, recomputed from the current
geometry before *every* λ and μ step). Boundary, non-manifold and unused
vertices never move; ``weights`` in [0,1] scale both steps of a vertex
(:func:`.smoothing.movable_weights`). Pure numpy, no bpy.
"""

from __future__ import annotations

import numpy as np

from .smoothing import _iterate_cotan, _iterate_uniform
from .topology import check_count

__all__ = ["METHODS", "taubin_mu", "taubin_gains", "smooth_taubin"]

#: Laplacian directions by their Blender enum identifiers (as in :mod:`.smoothing`).
METHODS = ("UNIFORM", "COTAN")


def taubin_mu(lam=0.5, pass_band=0.1):
    """The inflation factor ``μ = 1 / (k_PB − 1/λ)`` (a float < −λ).

    ``lam``: λ > 0, the smoothing factor. ``pass_band``: ``k_PB``, with
    ``0 < k_PB < 1/λ``; typical values 0.01–0.1 (smaller keeps fewer
    frequencies but needs more iterations). ``ValueError`` otherwise.
    """
    lam = float(lam)
    pass_band = float(pass_band)
    if not (np.isfinite(lam) and lam > 0.0):
        raise ValueError(f"Taubin smoothing needs a finite step (lambda) above 0, not {lam:g} (0.5 is the usual one)")
    if not (np.isfinite(pass_band) and 0.0 < pass_band < 1.0 / lam):
        raise ValueError(
            f"pass band must be between 0 and 1/lambda = {1.0 / lam:g} (exclusive), not {pass_band}"
        )
    return 1.0 / (pass_band - 1.0 / lam)


def largest_stable_step(pass_band=0.1):
    """The largest λ whose Taubin pair with ``μ = taubin_mu(λ, pass_band)`` is stable (the finest
    detail's factor ``|f(2)|`` of :func:`taubin_gains` at most 1), to 1e-12. Every λ ≤ ½ is; above
    ½, ``|f(2)| = (2λ - 1)(1 - 2μ)`` grows with λ, towards ``4λ² - 1`` as the pass band goes to 0:
    so never above ``1/√2``, whatever the pass band (0.6996 at the default 0.1)."""
    taubin_mu(0.5, pass_band)  # (ValueError for a pass band no step can take)
    pass_band = float(pass_band)
    low, high = 0.5, min(1.0 / pass_band, 1.0 / np.sqrt(2.0))
    while high - low > 1e-12:
        middle = 0.5 * (low + high)
        if taubin_gains(middle, taubin_mu(middle, pass_band))[1] <= 1.0:
            low = middle
        else:
            high = middle
    return low


def taubin_gains(lam, mu):
    """``(pass_band_peak, finest)``: the largest factor ``f(k) = (1 − λk)(1 − μk)`` one iteration
    applies to a frequency ``k`` in ``[0, 2]`` (at ``k* = (λ + μ) / 2λμ``, Taubin's slight boost
    of the pass band: 1.0007 at the defaults), and ``|f(2)|``, the finest detail's factor.

    ``finest > 1`` is unstable: the finest detail grows by that factor every iteration
    (:func:`smooth_taubin` refuses it). ``pass_band_peak ** iterations`` is how much the boosted
    frequencies grow over a whole run: ×1.007 for 10 default iterations, ×306 for 50 with
    ``k_PB = 0.99``.
    """
    f = lambda k: (1.0 - lam * k) * (1.0 - mu * k)  # noqa: E731
    peak_at = (lam + mu) / (2.0 * lam * mu)
    return max(1.0, f(min(max(peak_at, 0.0), 2.0))), abs(f(2.0))


def smooth_taubin(V, topology, method="UNIFORM", iterations=10, lam=0.5, pass_band=0.1,
                  weights=None, progress=None, mu=None):
    """Taubin λ|μ smoothing of ``V`` without shrinkage.

    Parameters
    ----------
    V : (n,3) array_like of float
        Vertex positions (any length unit). Not modified; computed in float64.
    topology : MeshTopology
        Connectivity of ``V``.
    method : {'UNIFORM', 'COTAN'}
        Laplacian direction: uniform ``L_U`` (moves vertices along the surface
        too, regularizing triangles) or cotan-normalized ``L̄_B`` (moves them
        mostly along the normal; weights recomputed before every step).
    iterations : int ≥ 0
        Number of λ|μ pairs (one iteration = one λ step then one μ step).
    lam : float > 0
        λ, the shrinking step (default 0.5, SPEC's λ).
    pass_band : float in (0, 1/λ)
        ``k_PB``; sets ``μ = 1/(k_PB − 1/λ)`` (default 0.1 → μ ≈ −0.5263).
    weights : (n,) array_like of float in [0,1], optional
        Per-vertex step factor (1 moves fully, 0 pins, values in between
        scale both the λ and the μ step; clipped; NaN or infinite weights are
        refused, :func:`~.smoothing.movable_weights`).
    progress : callable, optional
        ``progress(i, iterations)`` after each completed iteration.
    mu : float, optional
        Give μ directly instead of through ``pass_band`` (must be < −λ).

    Returns
    -------
    (n,3) float64 new positions. Boundary, non-manifold and unused vertices,
    and vertices with weight 0, are returned bit-exactly unchanged.

    Raises
    ------
    ValueError
        Non-finite coordinates, negative ``iterations``, invalid λ/k_PB/μ, an
        unstable pair (the finest detail would grow, :func:`taubin_gains`),
        unknown ``method``, or factors so large that positions would overflow.
    TypeError
        ``iterations`` not a whole number (2.7 is not read as 2, nor True as 1).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    iterations = check_count(iterations, "iterations")
    lam = float(lam)
    from_pass_band = mu is None
    if from_pass_band:
        mu = taubin_mu(lam, pass_band)
    else:
        mu = float(mu)
        if not (np.isfinite(lam) and lam > 0.0):
            raise ValueError(f"Taubin smoothing needs a finite step (lambda) above 0, not {lam:g} (0.5 is the usual one)")
        if not (np.isfinite(mu) and mu < -lam):
            raise ValueError(f"mu must be a finite number below -lambda = {-lam:g}, not {mu}")

    finest = taubin_gains(lam, mu)[1]
    if finest > 1.0 + 1e-12:
        # (Step and Pass Band: as the Blender panel names them.) A smaller pass band barely helps:
        # the step decides (above 1/√2 none is stable).
        if from_pass_band:
            given = f"step (lambda) {lam:g} and pass band {float(pass_band):g} (mu {mu:g})"
            advice = f"use a step of at most {np.floor(largest_stable_step(pass_band) * 100) / 100:g}"
        else:
            given, advice = f"lambda {lam:g} and mu {mu:g}", "use a smaller lambda or a mu closer to -lambda"
        raise ValueError(f"Taubin smoothing with {given} is unstable: the finest detail "
                         f"grows {finest:.4g}x every iteration; {advice}")
    diverged = (f"Taubin smoothing diverged (lambda {lam:g}, mu {mu:g}, {iterations} iterations)",
                "use a smaller step and pass band")
    iterate = _iterate_uniform if method == "UNIFORM" else _iterate_cotan
    return iterate(V, topology, iterations, (lam, mu), weights, progress, diverged)
