"""Implicit (backward Euler) Laplace–Beltrami smoothing, and enclosed volume.

Desbrun, Meyer, Schröder, Barr (1999), "Implicit fairing of irregular meshes
using diffusion and curvature flow". One step of the heat flow
``∂x/∂t = L_B x`` taken backward in time::

    (M − t L) x' = M x

- ``M = diag(A)``, ``A`` the barycentric vertex area of SPEC 1.2 (one third
  of the incident triangle areas; the lumped mass matrix), length².
- ``L`` the symmetric cotan matrix, ``(L x)_i = ½ Σ_j w_ij (x_j − x_i)`` with
  ``w_ij = cot α_ij + cot β_ij`` (one term on a boundary edge, all terms on a
  non-manifold edge; degenerate triangles contribute nothing), i.e.
  ``L_ij = ½ w_ij`` (i ≠ j) and ``L_ii = −½ Σ_j w_ij``. ``L`` is negative
  semi-definite and dimensionless, and ``M⁻¹ L`` is exactly SPEC 1.2's
  ``L_B = (1/2A) Σ w_ij (x_j − x_i)``.

``M − t L`` is symmetric positive definite for ``t ≥ 0``, so the step is
unconditionally stable: any time step gives finite, smooth output (large
steps flatten the mesh towards a point/the boundary, they never blow up).
Without ``preserve_volume`` a closed surface shrinks towards its centroid
(a huge ``t̃`` with several iterations collapses it to, numerically, a
point). One very large step keeps only the lowest Laplacian modes, so the
result is round but small; *many* very large steps (``t̃ ≳ 100``) let the
slowest of those modes win and stretch the shape along one axis, so prefer
a moderate ``t̃`` (1–10) and more iterations.

Time step, scale independent. The user gives a dimensionless ``t̃``
(``time_step``); Lapis uses ``t = t̃ · h̄²`` with ``h̄`` the mean length of the
input's polygon edges (``time_unit='EDGE'``, the default), or
``t = t̃ · area`` with the input's total surface area (``time_unit='AREA'``).
Both are measured once, on the input, and kept for all iterations; each
edge-connected part gets its own (``part_time_scales``), so a part is smoothed
as if alone, as by the explicit smoothers. The time stays fixed while the
mesh shrinks, so the flow speeds up as it goes (mean curvature flow: a sphere
of radius r vanishes after a total time of about r²/4); a step that leaves a
part more than :data:`MAX_SPREAD_GROWTH` times as spread out is refused
(``ValueError``), as an unstable solve or rescale. Scaling
the mesh by ``s`` scales ``M`` and ``t`` by ``s²`` and leaves ``L`` alone, so
the result scales by ``s`` exactly (up to round-off). ``'EDGE'`` ties the
step to the sampling: on a regular triangulation ``t̃ = 1/8`` is about one
explicit SPEC 2.1 step (λ = ½), so ``t̃ = 1`` (default) removes noise like ~8
explicit iterations, independently of the object's size. ``'AREA'`` ties it
to the shape: the same ``t̃`` smooths a coarse and a fine tessellation of the
same surface alike (diffusion length ``≈ √(t̃·area)``); it needs more CG
iterations on fine meshes.

Constraints. Boundary, non-manifold and unused vertices, vertices with
weight 0 and vertices with zero area are Dirichlet constraints: they keep
their positions and their terms move to the right-hand side. The system is
solved for the displacement ``d = x' − x`` of the free vertices ``U``::

    (M − t L)_UU d_U = t (L x)_U

Fractional weights ``w ∈ (0,1)``: the vertex is free in the solve and its
result is blended, ``x_new = x + w (x' − x)`` (1 moves fully, 0 pins).

Solver: numpy-only conjugate gradient with a Jacobi (diagonal)
preconditioner on all three coordinates at once; the matrix is applied by a
CSR product in numpy (``np.take`` + ``np.add.reduceat`` over the directed
edges of the triangulation, sorted by vertex; the sparsity structure is built
once per topology and cached; dot products avoid BLAS, whose thread pool
made each one ~100x slower on a busy machine). Stops when ``‖r‖ ≤ tol ‖b‖`` for every
coordinate (relative, default 1e-10), or after ``cg_max_iterations``. No
scipy at run time.

Volume preservation (``preserve_volume=True``): after every step the free
vertices of each edge-connected part are scaled about the centroid of that
part's solid so that its enclosed volume equals the input's (one scale for the
whole mesh would push separate parts apart). Vertex ``i`` moves to
``x_i + (s − 1) w_i (x_i − c)`` (pinned vertices stay, weights blend as
above); the volume is then a cubic polynomial in ``s``, solved by Newton's
method to rounding. Only done when the triangulated surface is closed and consistently
oriented (every edge is used as often in one direction as in the other, so
the volume does not depend on the origin); otherwise (open meshes, holes,
inconsistent winding) the rescaling is skipped and the result's info says
so (``volume_preserved=False`` with a message). Pure numpy, no bpy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .laplace import Workspace, _vertex_areas_soa, check_finite, check_topology, geometry_of
from .manifold import connected_parts
from .smoothing import movable_weights
from .topology import check_count

__all__ = [
    "TIME_UNITS",
    "ImplicitSmoothingInfo",
    "smooth_implicit",
    "enclosed_volume",
    "is_closed_oriented",
    "time_scale",
    "part_time_scales",
]

#: How the dimensionless ``time_step`` is made a time (length²): mean edge length² or area.
TIME_UNITS = ("EDGE", "AREA")

#: Default relative CG tolerance ``‖r‖ / ‖b‖`` per coordinate.
CG_TOLERANCE = 1e-10

#: Default bound on CG iterations per implicit step.
CG_MAX_ITERATIONS = 2000


@dataclass
class ImplicitSmoothingInfo:
    """What :func:`smooth_implicit` did.

    Attributes:
        converged: every CG solve reached the tolerance.
        cg_iterations: CG iterations of each implicit step (the most of x, y, z).
        residuals: final true relative residual ``‖b − A d‖ / ‖b‖`` of each step (worst of x, y, z).
        time: the absolute time step ``t``, in length² units, of the largest connected part (each
            part is smoothed as if alone, with its own ``t``).
        length_scale: that part's ``h̄`` (``'EDGE'``) or ``√area`` (``'AREA'``), length units.
        free_vertices: number of vertices solved for in the last step (0 when no step ran).
        volume_preserved: the volume rescaling was applied (after every step).
        volume_before: enclosed volume of the input (``None`` when not requested).
        volume_after: enclosed volume of the result (``None`` when not requested).
        message: why the volume was not preserved, or ``''``.
        smallest_spread: the smallest ratio over the moved parts of a part's spread (RMS distance
            of its vertices from their mean) after the steps to before (1.0 when nothing moved).
        shrunk_parts: how many parts shrank below :data:`SHRUNK_SPREAD` of their spread (big
            steps collapse small closed parts: a sphere of radius r after a total time of r²/4).
    """

    converged: bool = True
    cg_iterations: list = field(default_factory=list)
    residuals: list = field(default_factory=list)
    time: float = 0.0
    length_scale: float = 0.0
    free_vertices: int = 0
    volume_preserved: bool = False
    volume_before: float | None = None
    volume_after: float | None = None
    message: str = ""
    smallest_spread: float = 1.0
    shrunk_parts: int = 0


#: A part smoothed to less than this fraction of its spread counts in :attr:`ImplicitSmoothingInfo.shrunk_parts`.
SHRUNK_SPREAD = 0.1


# -- volume -------------------------------------------------------------------------------


def _triple(a, b, c):
    """Row-wise ``a · (b × c)`` of (3,m) coordinate arrays: (m,)."""
    return (a[0] * (b[1] * c[2] - b[2] * c[1])
            + a[1] * (b[2] * c[0] - b[0] * c[2])
            + a[2] * (b[0] * c[1] - b[1] * c[0]))


def enclosed_volume(V, topology):
    """Signed volume enclosed by the triangulated surface, by the divergence theorem.

    ``V: (n,3) float``; returns a float in length³ units,
    ``Σ_t p0 · (p1 × p2) / 6`` over the triangles of ``topology`` (polygons
    triangulated as everywhere in Lapis). Positive for a closed surface with
    outward (counter-clockwise seen from outside) winding, negative for
    inward winding. Exact for closed, consistently oriented surfaces (see
    :func:`is_closed_oriented`); for open surfaces the value depends on the
    origin (it is the volume of the cone from the origin over the surface).
    """
    X = check_finite(V, topology)
    T = topology.corners_by_triangle_corner
    p = [X[T[k]].T for k in range(3)]
    return float(_triple(p[0], p[1], p[2]).sum() / 6.0)


# -- cached sparsity structure ------------------------------------------------------------


class _Structure:
    """Triangulation edges and the CSR pattern of ``L``, from connectivity only."""

    def __init__(self, topology):
        n = topology.n_vertices
        T = topology.corners_by_triangle_corner  # (3,m)
        m = T.shape[1]
        # Edge opposite corner k joins corners k+1 and k+2; flat index k*m + t matches
        # the (3,m) corner-major layout of the cotangents.
        a = np.concatenate((T[1], T[2], T[0]))
        b = np.concatenate((T[2], T[0], T[1]))
        keys = np.minimum(a, b)
        keys *= np.int64(n)
        keys += np.maximum(a, b)
        order = np.argsort(keys)  # equal keys are the same edge: stability is not needed
        sorted_keys = keys[order]
        first = np.empty(len(keys), dtype=bool)
        if len(keys):
            first[0] = True
            np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=first[1:])
        edge_of_sorted = np.cumsum(first) - 1
        self.edge_of_corner = np.empty(3 * m, dtype=np.int64)
        self.edge_of_corner[order] = edge_of_sorted  # (3m,) undirected edge of each corner's edge
        self._T = T  # topology's own cached array, for the (lazy) orientation check
        del a, b, keys
        unique = sorted_keys[first]
        self.n_edges = len(unique)
        ei = unique // n
        ej = unique - ei * n
        self.self_loop = ei == ej  # only from triangles with a repeated vertex: no coupling
        self._closed_oriented = None
        # Directed entries (target, source, undirected edge), sorted by target.
        target = np.concatenate((ei, ej))
        source = np.concatenate((ej, ei))
        order = np.argsort(target, kind="stable")
        target = target[order]
        self.source = source[order]
        self.edge = np.where(order < self.n_edges, order, order - self.n_edges)
        if len(target):
            starts = np.flatnonzero(np.concatenate(([True], target[1:] != target[:-1])))
        else:
            starts = np.zeros(0, dtype=np.int64)
        self.starts = starts
        self.rows = target[starts]  # vertices with at least one edge
        self.all_rows = len(self.rows) == n

    @property
    def closed_oriented(self):
        """Every undirected edge is used as often as a→b as b→a (computed on first use)."""
        if self._closed_oriented is None:
            T = self._T
            a = np.concatenate((T[1], T[2], T[0]))
            b = np.concatenate((T[2], T[0], T[1]))
            sign = np.where(a < b, 1.0, -1.0)
            balance = np.bincount(self.edge_of_corner, weights=sign, minlength=self.n_edges)
            self._closed_oriented = bool(self.n_edges) and not np.any(balance[~self.self_loop])
        return self._closed_oriented


def _structure(topology):
    """The solver's structure, kept with the topology's other tables (so the cache's memory
    budget counts it and can drop it)."""
    return topology.cached("lapis_implicit_structure", lambda: _Structure(topology))


def is_closed_oriented(topology):
    """True when every triangulation edge is used equally often in both directions.

    Then the surface bounds a solid (a 2-cycle) and :func:`enclosed_volume`
    does not depend on the origin. False for open meshes (boundary edges) and
    inconsistently wound ones.
    """
    return _structure(check_topology(topology)).closed_oriented


# -- time step ----------------------------------------------------------------------------


def time_scale(V, topology, time_unit="EDGE"):
    """Length² factor turning the dimensionless ``time_step`` into ``t``; and its length.

    Returns ``(factor, length)``: ``'EDGE'`` → ``(h̄², h̄)``, ``h̄`` the mean
    polygon-edge length; ``'AREA'`` → ``(area, √area)``, the total area of
    the non-degenerate triangles.
    """
    X = check_finite(V, topology)
    if time_unit == "EDGE":
        if len(topology.edges) == 0:
            return 0.0, 0.0
        h = float(_edge_lengths(X, topology).mean())
        return h * h, h
    if time_unit == "AREA":
        area = float(geometry_of(np.ascontiguousarray(X.T), topology).double_area.sum() * 0.5)
        return area, area ** 0.5
    raise ValueError(f"time_unit must be one of {TIME_UNITS}, not {time_unit!r}")


def _edge_lengths(X, topology):
    """(e,) float64 length of each polygon edge of ``topology`` at ``X: (n,3)``."""
    e = topology.edges
    sq = np.zeros(len(e))
    for c in range(3):
        d = X[e[:, 1], c] - X[e[:, 0], c]
        d *= d
        sq += d
    return np.sqrt(sq, out=sq)


def part_time_scales(V, topology, time_unit="EDGE"):
    """:func:`time_scale` of each edge-connected part (:func:`~.manifold.connected_parts`), so
    that each part is smoothed as if alone: ``(factor (count,), length (count,))``, 0 for a
    part without edges (or triangles, for ``'AREA'``)."""
    X = check_finite(V, topology)
    part, count = connected_parts(topology)
    if time_unit == "EDGE":
        edge_part = part[topology.edges[:, 0]]
        edges_per_part = np.bincount(edge_part, minlength=count)
        total = np.bincount(edge_part, weights=_edge_lengths(X, topology), minlength=count)
        length = np.divide(total, edges_per_part, out=np.zeros(count), where=edges_per_part > 0)
        return length * length, length
    if time_unit == "AREA":
        double_area = geometry_of(np.ascontiguousarray(X.T), topology).double_area
        area = np.bincount(part[topology.triangles[:, 0]], weights=0.5 * double_area, minlength=count)
        return area, np.sqrt(area)
    raise ValueError(f"time_unit must be one of {TIME_UNITS}, not {time_unit!r}")


def _part_spread(X, part, count):
    """(count,) root-mean-square distance of each part's vertices from their mean, ``X: (3,n)``."""
    size = np.maximum(np.bincount(part, minlength=count), 1)
    spread = np.zeros(count)
    for c in range(3):
        mean = np.bincount(part, weights=X[c], minlength=count) / size
        d = X[c] - mean[part]
        spread += np.bincount(part, weights=d * d, minlength=count)
    return np.sqrt(spread / size)


#: A step that leaves a part more than this many times as spread out as the input is refused:
#: diffusion only contracts, and volume-preserving smoothing rounds a shape, which brings its
#: vertices closer to their center; a growth means a solve or a rescale went wrong.
MAX_SPREAD_GROWTH = 2.0


# -- the solve ----------------------------------------------------------------------------


class _System:
    """``A = diag − t W`` restricted to the free vertices, applied coordinate by coordinate
    (``t: (n,)``, each part's time step at its vertices)."""

    def __init__(self, structure, half_cot, area, t, free):
        s = structure
        w = np.bincount(s.edge_of_corner, weights=half_cot, minlength=s.n_edges)  # ½ w_ij
        w[s.self_loop] = 0.0
        wd = w[s.edge]  # per directed entry, sorted by target
        n = len(area)
        degree = np.zeros(n)  # Σ_j ½ w_ij
        if len(wd):
            degree[s.rows] = np.add.reduceat(wd, s.starts)
        self.structure = s
        self.w = wd  # ½ w_ij
        self.degree = degree
        self.t = t  # (n,) per vertex: each part's own, constant over the part (A stays symmetric)
        self.tw = t[s.source] * wd
        self.diag = area + t * degree
        self.free = free & (self.diag > 0.0)
        self.free_f = self.free.astype(np.float64)
        self.inv_diag = np.zeros(n)
        np.divide(1.0, self.diag, out=self.inv_diag, where=self.free)
        self.buffer = np.empty(len(wd))

    def _neighbour_sum(self, y, weights, out):
        """``out -= Σ_j weights_ij y_j`` per vertex (``out`` (n,))."""
        s = self.structure
        if not len(weights):
            return out
        np.take(y, s.source, out=self.buffer, mode="clip")
        self.buffer *= weights
        sums = np.add.reduceat(self.buffer, s.starts)
        if s.all_rows:
            out -= sums
        else:
            out[s.rows] -= sums
        return out

    def apply(self, y, out):
        """``out = (M − t L)_UU y`` for ``y`` (n,) zero outside ``U``; zero outside ``U``."""
        np.multiply(self.diag, y, out=out)
        self._neighbour_sum(y, self.tw, out)
        out *= self.free_f
        return out

    def rhs(self, x, out):
        """``t (L x)_U = t (Σ_j ½ w_ij x_j − degree x)`` on ``U``, 0 elsewhere."""
        np.multiply(self.degree, x, out=out)
        self._neighbour_sum(x, self.w, out)  # out = degree x − Σ ½ w x_j = −(L x)
        out *= -self.t
        out *= self.free_f
        return out


def _dot(a, b):
    """``a · b`` of 1-D float64 arrays without BLAS (its thread pool costs more than it saves here)."""
    return float(np.einsum("i,i->", a, b))


def _cg(system, B, tol, max_iterations):
    """Preconditioned CG for ``A D = B`` column-wise; ``B``: (3,n). Returns ``(D, its, residual, converged)``.

    A column that reaches ``max_iterations`` gets its iterate with the smallest residual, not
    the last one: on badly conditioned systems (sliver triangles) the last can be worse than
    not moving at all.

    Each column is solved for ``B`` scaled by the power of two nearest ``1 / max|b|``: ``b`` grows
    as length³ and its squared norm as length⁶, which left float64 beyond about 1e51 and
    below 1e-54 (one iteration "converged" on an infinite norm; a norm of 0 stopped before the
    first). A power of two scales every iterate exactly, so the solution is the same, bit for
    bit, wherever the norms fit. A residual that is not a number is never converged.
    """
    _, exponent = np.frexp(np.max(np.abs(B), axis=1) if B.shape[1] else np.zeros(len(B)))
    scale = np.ldexp(1.0, -exponent)[:, None]  # (3,1); 1 for a column of zeros (or NaN)
    B = B * scale
    D = np.zeros_like(B)
    best = np.zeros_like(B)  # the iterate with the smallest residual so far, per column
    best_rr = np.einsum("ij,ij->i", B, B)  # that of D = 0
    R = B.copy()
    Z = R * system.inv_diag
    P = Z.copy()
    Q = np.empty_like(B)
    rz = np.einsum("ij,ij->i", R, Z)
    b_norm = np.sqrt(np.einsum("ij,ij->i", B, B))
    active = b_norm > 0.0
    failed = np.zeros(len(B), dtype=bool)
    iterations = 0
    while active.any() and iterations < max_iterations:
        iterations += 1
        for c in np.flatnonzero(active):
            p, q, r, z, d = P[c], Q[c], R[c], Z[c], D[c]
            system.apply(p, q)
            pq = _dot(p, q)
            if not pq > 0.0:  # exact solution reached (or breakdown): stop this column
                active[c] = False
                failed[c] = pq != pq  # (NaN: no number came out; the residual says how far it is)
                continue
            alpha = rz[c] / pq
            d += alpha * p
            q *= alpha
            r -= q
            rr = _dot(r, r)
            if rr <= (tol * b_norm[c]) ** 2:
                active[c] = False
                continue
            if rr < best_rr[c]:
                best_rr[c] = rr
                best[c] = d
            np.multiply(r, system.inv_diag, out=z)
            rz_new = _dot(r, z)
            p *= rz_new / rz[c]
            p += z
            rz[c] = rz_new
    for c in np.flatnonzero(active):  # stopped by max_iterations
        D[c] = best[c]
    # True residual, reported (the recurrence can drift from it).
    residuals = [0.0]
    for c in range(3):
        if not b_norm[c] > 0.0:  # (0: nothing to solve; NaN: a right-hand side that is no number)
            residuals.append(0.0 if b_norm[c] == 0.0 else np.nan)
            continue
        system.apply(D[c], Q[c])
        Q[c] -= B[c]
        residuals.append(float(np.sqrt(_dot(Q[c], Q[c]))) / b_norm[c])
    worst = float(np.max(residuals))  # (NaN propagates: Python's max(0.0, nan) is 0.0)
    D /= scale
    return D, iterations, worst, not active.any() and not failed.any() and worst == worst


def smooth_implicit(V, topology, iterations=1, time_step=1.0, weights=None, preserve_volume=False,
                    progress=None, time_unit="EDGE", tolerance=CG_TOLERANCE,
                    cg_max_iterations=CG_MAX_ITERATIONS):
    """Implicit Laplace–Beltrami smoothing: ``iterations`` backward-Euler steps of ``(M − tL) x' = M x``.

    Parameters
    ----------
    V : (n,3) array_like of float
        Vertex positions (any length unit). Not modified; computed in float64.
    topology : MeshTopology
        Connectivity of ``V``; polygons are triangulated as everywhere in Lapis.
    iterations : int ≥ 0
        Number of implicit steps; each rebuilds ``L`` and ``M`` from the
        current geometry (the time ``t`` stays the one measured on the input).
    time_step : float ≥ 0
        Dimensionless ``t̃``; ``t = t̃ · h̄²`` (``time_unit='EDGE'``, default,
        ``h̄`` = mean polygon-edge length of the input) or ``t = t̃ · area``
        (``'AREA'``). Default 1.0 (≈ 8 explicit λ = ½ steps on a regular
        mesh). Any size is stable; 0 returns the input.
    weights : (n,) array_like of float in [0,1], optional
        0 pins a vertex (Dirichlet constraint), 1 moves it fully, values in
        between blend ``x + w (x' − x)`` (clipped; NaN or infinite weights are
        refused, :func:`~.smoothing.movable_weights`).
    preserve_volume : bool
        Rescale after each step so the enclosed volume equals the input's
        (closed, consistently oriented meshes only; otherwise skipped and
        reported in the info).
    progress : callable, optional
        ``progress(i, iterations)`` after each step.
    time_unit : {'EDGE', 'AREA'}
        See ``time_step``.
    tolerance : float
        Relative CG residual ``‖r‖/‖b‖`` per coordinate (default 1e-10).
    cg_max_iterations : int
        Bound on CG iterations per step (default 2000). When reached the best
        iterate is used and ``info.converged`` is False.

    Returns
    -------
    (positions, info) : ((n,3) float64, ImplicitSmoothingInfo)
        Boundary, non-manifold, unused and weight-0 vertices are returned
        bit-exactly unchanged (unless ``preserve_volume`` rescales a closed
        mesh: pinned vertices still stay, free ones are scaled).

    Raises
    ------
    ValueError
        Non-finite coordinates, negative ``iterations``, a negative or
        non-finite ``time_step``, an unknown ``time_unit``, a tolerance not in
        (0, 1), or ``cg_max_iterations`` < 1; a step that leaves a part more than
        :data:`MAX_SPREAD_GROWTH` times as spread out (the input is not changed; when the part is
        too small for float64 to resolve where it is, the message says that instead).
    TypeError
        ``iterations`` or ``cg_max_iterations`` not a whole number (2.7, True).
    """
    iterations = check_count(iterations, "iterations")
    time_step = float(time_step)
    if not (np.isfinite(time_step) and time_step >= 0.0):
        raise ValueError(f"time step must be a finite number ≥ 0, not {time_step}")
    if time_unit not in TIME_UNITS:
        raise ValueError(f"time_unit must be one of {TIME_UNITS}, not {time_unit!r}")
    tolerance = float(tolerance)
    if not (0.0 < tolerance < 1.0):
        raise ValueError(f"tolerance must be between 0 and 1, not {tolerance}")
    cg_max_iterations = check_count(cg_max_iterations, "cg_max_iterations", minimum=1)

    V = check_finite(V, topology)
    X = np.ascontiguousarray(V.T)  # (3,n) coordinate rows; a copy, the input is not modified
    n = X.shape[1]
    info = ImplicitSmoothingInfo()
    part, count = connected_parts(topology)
    factors, lengths = part_time_scales(V, topology, time_unit)
    t = time_step * factors[part]  # (n,): each part smoothed as if alone
    largest = int(np.argmax(np.bincount(part, minlength=count))) if count else 0
    info.time = float(time_step * factors[largest]) if count else 0.0
    info.length_scale = float(lengths[largest]) if count else 0.0
    w = movable_weights(topology, weights)
    free = w > 0.0
    T = topology.corners_by_triangle_corner
    structure = _structure(topology)

    target_volumes = None
    triangle_part = part[T[0]]
    if preserve_volume:
        info.volume_before = enclosed_volume(V, topology)
        volumes = _part_volumes_and_centroids(X, T, triangle_part, count)[0]
        solid = np.bincount(triangle_part, minlength=count) > 0  # (parts with triangles)
        if not structure.closed_oriented:
            info.message = ("volume not preserved: the mesh is not closed (or its faces are not "
                            "consistently oriented), so it encloses no volume (close its holes first, or smooth "
                            "without preserving the volume)")
        elif not np.all(volumes[solid] != 0.0):
            info.message = "volume not preserved: a part of the mesh encloses zero volume"
        else:
            target_volumes = volumes

    nothing_moves = not np.any(t > 0.0) or not free.any() or structure.n_edges == 0
    iterations_to_run = 0 if nothing_moves else iterations
    spread_before = _part_spread(X, part, count) if iterations_to_run else None

    work = Workspace()
    B = np.empty((3, n))
    for i in range(iterations_to_run):
        g = geometry_of(X, topology, work)
        half_cot = 0.5 * np.ascontiguousarray(g.cot.T).reshape(-1)  # corner-major (3m,)
        area = _vertex_areas_soa(n, T, g, "barycentric")
        system = _System(structure, half_cot, area, t, free)
        info.free_vertices = int(system.free.sum())
        for c in range(3):
            system.rhs(X[c], B[c])
        D, its, residual, converged = _cg(system, B, tolerance, cg_max_iterations)
        info.cg_iterations.append(its)
        info.residuals.append(residual)
        info.converged = info.converged and converged
        D *= w  # fractional weights blend x + w (x' − x); w = 0 ⇒ D = 0 exactly
        X += D
        if target_volumes is not None:
            ok, msg = _rescale_volumes(X, T, w, part, triangle_part, solid, target_volumes)
            if not ok:
                info.message = msg
                target_volumes = None
        growths = _part_spread(X, part, count) / np.maximum(spread_before, np.finfo(float).tiny)
        growth = float(np.max(growths))
        if not growth <= MAX_SPREAD_GROWTH:
            worst = int(np.argmax(np.where(np.isnan(growths), np.inf, growths)))
            _refuse_unresolved_part(V, part == worst, float(lengths[worst]), time_unit)
            raise ValueError(f"implicit smoothing went unstable at this time step: after solver step {i + 1} the mesh "
                             f"spread out {growth:.3g} times (smoothing only draws it together); use a smaller "
                             "Time Step")
        if progress is not None:
            progress(i + 1, iterations)
    if iterations_to_run:
        moved = spread_before > 0.0
        ratios = growths[moved]
        if len(ratios):
            info.smallest_spread = float(ratios.min())
            info.shrunk_parts = int(np.count_nonzero(ratios < SHRUNK_SPREAD))
    if iterations_to_run == 0 and progress is not None:
        for i in range(iterations):
            progress(i + 1, iterations)

    out = np.ascontiguousarray(X.T)
    if preserve_volume:
        info.volume_after = enclosed_volume(out, topology)
        info.volume_preserved = target_volumes is not None  # (nothing moved: the input's volume)
    return out, info


#: A part whose length scale is below this many times the spacing of float64 numbers at its
#: coordinates (``np.spacing(max |x|)``) is not resolved: its positions are rounded to a few
#: steps of that spacing, and so are its edges and angles.
MIN_RESOLVED_STEPS = 1e4


def _refuse_unresolved_part(V, members, length, time_unit):
    """``ValueError`` naming the resolution, for a part (``members: (n,) bool``, ``length`` its
    :func:`part_time_scales` length) that a step spread out, when its length is below
    :data:`MIN_RESOLVED_STEPS` float64 steps at its coordinates: a smaller time step would not help
    there. (Only on that refusal: one pass over the positions.)"""
    largest = float(np.abs(V[members]).max(initial=0.0))
    spacing = float(np.spacing(largest))
    if not length < MIN_RESOLVED_STEPS * spacing:
        return
    what = "mean edge length" if time_unit == "EDGE" else "size (the square root of its area)"
    raise ValueError(f"implicit smoothing cannot smooth a part of the mesh that is too small for where it is: its {what}, "
                     f"{length:.3g}, is only {length / spacing:.3g} times the spacing of float64 numbers at its "
                     f"coordinates ({spacing:.3g} at {largest:.3g}), so rounding decides its shape; move it nearer "
                     "the origin or scale it up")


def _part_volumes_and_centroids(X, T, triangle_part, count):
    """(count,) enclosed volume and (3,count) centroid of each part's solid, ``X: (3,n)``."""
    p = [X[:, T[k]] for k in range(3)]
    det = _triple(p[0], p[1], p[2])
    six_volume = np.bincount(triangle_part, weights=det, minlength=count)
    centroid = np.zeros((3, count))  # (0 for a part enclosing nothing)
    for c in range(3):
        moment = np.bincount(triangle_part, weights=(p[0][c] + p[1][c] + p[2][c]) * det, minlength=count)
        np.divide(moment, 4.0 * six_volume, out=centroid[c], where=six_volume != 0.0)
    return six_volume / 6.0, centroid


def _rescale_volumes(X, T, w, part, triangle_part, solid, targets):
    """Scale each part's free vertices about its solid's centroid so that its volume is its
    ``targets`` entry; in place. ``solid``: (count,) bool, the parts with triangles (the others stay).

    Vertex ``i`` moves to ``a_i + s b_i`` with ``b_i = w_i (x_i − c)``, ``a_i = x_i − b_i``;
    each part's volume is a cubic in its ``s``, solved by Newton's method from ``(target/V)^⅓``
    (the root when nothing is pinned). Returns ``(ok, message)``; on failure ``X`` is unchanged.
    """
    count = len(solid)
    volume, centre = _part_volumes_and_centroids(X, T, triangle_part, count)
    if not np.all(np.sign(volume[solid]) * np.sign(targets[solid]) > 0.0):  # (the product of two volumes
        # is length⁶: it left float64 beyond about 1e51 and below 1e-54)
        return False, "volume not preserved: smoothing turned the mesh (or a part of it) inside out or flat"
    Bv = (X - centre[:, part]) * w
    Av = X - Bv
    a = [Av[:, T[k]] for k in range(3)]
    b = [Bv[:, T[k]] for k in range(3)]

    def per_part(values):
        return np.bincount(triangle_part, weights=values, minlength=count)

    c0 = per_part(_triple(a[0], a[1], a[2]))
    c1 = per_part(_triple(b[0], a[1], a[2]) + _triple(a[0], b[1], a[2]) + _triple(a[0], a[1], b[2]))
    c2 = per_part(_triple(a[0], b[1], b[2]) + _triple(b[0], a[1], b[2]) + _triple(b[0], b[1], a[2]))
    c3 = per_part(_triple(b[0], b[1], b[2]))
    goal = 6.0 * targets
    s = np.ones(count)
    s[solid] = np.cbrt(targets[solid] / volume[solid])
    for _ in range(50):
        f = ((c3 * s + c2) * s + c1) * s + c0 - goal
        df = (3.0 * c3 * s + 2.0 * c2) * s + c1
        step = np.divide(f, df, out=np.zeros(count), where=solid & (df != 0.0))
        s -= step
        if not np.any(np.abs(step) > 1e-15 * np.abs(s)):
            break
    f = ((c3 * s + c2) * s + c1) * s + c0 - goal
    if not np.all((np.abs(f) <= 1e-9 * np.abs(goal))[solid] & (s[solid] > 0.0)):
        return False, "volume not preserved: no scale factor restores the volume (too many pinned vertices)"
    s[~solid] = 1.0
    X[:] = Av + s[part] * Bv
    return True, ""
