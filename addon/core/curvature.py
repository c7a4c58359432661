"""Per-vertex discrete curvature: uniform mean, Laplace–Beltrami mean, Gaussian.

The curvatures take ``V: (n,3) float64`` positions and a
:class:`~.topology.MeshTopology`, and return ``(values (n,) float64,
defined (n,) bool)`` (:func:`principal_curvatures`: ``(k1, k2, defined)``;
:func:`shape_index` and :func:`curvedness` take ``k1, k2`` and return one
``(n,)`` array). Where ``defined`` is False (boundary, non-manifold
and unused vertices, zero-area vertices) the value is 0.0 — never NaN — and
callers should show it distinctly.

Units: ``H_U`` is a length (it grows with the mesh), ``H`` is 1/length,
``K`` is 1/length². Pointwise convergence needs a regular mesh: on an icosphere or a torus grid,
``H`` and ``K`` with the mixed Voronoi area (``area='voronoi'``) tend to ``1/r`` and ``1/r²``
(order h²). With the barycentric reference area irregular vertices keep an error at any level:
an icosphere's valence-5 vertices ``H ≈ 1.15/r``, a UV sphere's poles ``0.75/r``. On irregularly
sampled meshes neither area converges pointwise (the discrete operators only converge weakly,
on average); the sum ``Σ K A`` is ``2πχ`` on every closed manifold mesh (Gauss–Bonnet).

Rounding: a triangle no higher than the rounding of its own corners' coordinates cannot be
told from a flat one, and its vertices get no mean curvature. What that rounding is depends on
how the positions were stored: the functions take it from ``V``'s dtype (float64: ``2^-53``
relative, float32: ``2^-24``), or from ``rounding=`` (the Blender operators pass
:data:`FLOAT32_ROUNDING`: Blender stores float32, Lapis computes on float64 copies).
"""

from __future__ import annotations

import numpy as np

from .manifold import coincident_vertices, connected_parts
from .laplace import (
    VERTEX_SUMS,
    _laplace_beltrami_from_sums,
    check_finite,
    corner_plan,
    largest_magnitude,
    uniform_laplacian,
    vertex_sums,
)

__all__ = [
    "KINDS",
    "uniform_mean_curvature",
    "mean_curvature",
    "gaussian_curvature",
    "principal_curvatures",
    "shape_index",
    "curvedness",
    "flat_curvedness",
    "zero_area_triangles",
    "rounding_height",
    "positions_rounding",
    "FLOAT32_ROUNDING",
    "FLOAT64_ROUNDING",
    "wound_inward",
    "part_volumes",
    "vertex_normals",
    "curvature_by_kind",
]

#: Curvature kinds by their Blender enum identifiers.
KINDS = ("UNIFORM_MEAN", "MEAN", "GAUSSIAN")


def uniform_mean_curvature(V, topology):
    """``H_U = ½ ‖L_U(v)‖`` (length units; depends on the triangulation, not only the shape), ≥ 0.

    ``V: (n,3)``. Returns ``(H_U (n,) float64, defined (n,) bool)``; 0.0 where not defined
    (fixed vertices: boundary, non-manifold, unused)."""
    L, defined = uniform_laplacian(V, topology)  # (which checks V)
    defined = defined & ~topology.fixed_vertices
    H = 0.5 * np.sqrt(np.einsum("ij,ij->i", L, L))
    return np.where(defined, H, 0.0), defined


def _summing(topology):
    """How :func:`~.laplace.vertex_sums` adds up corners for ``topology``: gathering with the
    corner plan when the topology has ``sums_on_plans`` (the Blender layer's: the operators
    build the plan beside their other checks; once built, a gather is faster than the scatter:
    260 vs 300 ms at 1M), else one ``bincount`` per row. One way per topology, whatever other
    calls built: the same bits every time."""
    if topology.sums_on_plans:
        return {"plan": corner_plan(topology)}
    return {"corner_parts": topology.corner_index_by_part}


#: Quantities that cost almost nothing beside others in one pass over the triangles: the angles
#: next to the cotangents (303 vs 301 ms at 1M), so a mean curvature call also prepares Gaussian.
_FREE_WITH = {"cotan": ("angle",)}


#: The relative rounding of float32 positions, as Blender stores them: ``2^-24``.
FLOAT32_ROUNDING = 2.0 ** -24
#: The relative rounding of float64 positions: ``2^-53`` (Lapis computes in float64, so no
#: positions are rounded less than this).
FLOAT64_ROUNDING = 2.0 ** -53


def positions_rounding(V, rounding=None):
    """The relative rounding of positions ``V`` as they were stored: ``rounding`` when given
    (e.g. :data:`FLOAT32_ROUNDING` for float64 copies of Blender's float32 positions), else
    ``V``'s own: ``2^-24`` for float32, ``2^-11`` for float16, ``2^-53`` for float64 and for
    integers or lists. Lapis computes in float64 whatever the input: never below ``2^-53``."""
    if rounding is None:
        dtype = getattr(V, "dtype", None)
        own = float(np.finfo(dtype).eps) / 2.0 if dtype is not None and dtype.kind == "f" else FLOAT64_ROUNDING
        return max(own, FLOAT64_ROUNDING)
    value = float(rounding)
    if not FLOAT64_ROUNDING <= value < 0.5:  # (also NaN)
        raise ValueError(f"rounding is the positions' relative rounding, from 2^-53 (float64) to below 0.5, "
                         f"e.g. 2^-24 for float32; not {rounding!r}")
    return value


def _curvature_sums(V, topology, quantities, area, rounding=None, thin_used=True):
    """:func:`~.laplace.vertex_sums` of ``quantities`` at positions ``V: (n,3) float64``,
    remembered with the topology for the last positions it saw (per vertex-area kind).

    ``rounding``: the positions' relative rounding (:func:`positions_rounding`; None: float64's),
    which decides the triangles too thin to tell from flat (among the ``"degenerate"`` ones).
    ``thin_used=False``: the caller does not use those, so sums remembered at another rounding
    serve too. Mean then Gaussian curvature of an unchanged mesh (the exercise's menu, principal
    curvatures) is one pass over the triangles: the second call costs a comparison of positions.
    """
    rounding = FLOAT64_ROUNDING if rounding is None else rounding
    key = ("curvature_sums", area)
    entry = topology.recalled(key)
    if (entry is not None and set(quantities) <= entry[1].keys() and (not thin_used or rounding == entry[2])
            and np.array_equal(entry[0], V)):
        return entry[1]
    wanted = set(quantities)
    for q in quantities:
        wanted.update(_FREE_WITH.get(q, ()))
    X = np.ascontiguousarray(V.T)
    sums = vertex_sums(X, topology.corners_by_triangle_corner, tuple(q for q in VERTEX_SUMS if q in wanted),
                       area, thin_rounding=FLAT_ROUNDING * rounding, **_summing(topology))
    topology.remember(key, (V.copy(), sums, rounding))  # V: float64 from check_finite
    return sums


def rounding_height(V, rounding=None):
    """The rounding of positions ``V: (n,3)`` as a length: ``FLAT_ROUNDING · u · max|V|`` with
    ``u`` their relative rounding (:func:`positions_rounding`: ``2^-24`` for float32, as Blender
    stores them; 0 for no vertices). Rounding moves a vertex by up to ``u · |x|`` per coordinate:
    shapes below this size are decided by rounding."""
    return FLAT_ROUNDING * positions_rounding(V, rounding) * largest_magnitude(V)


def vertex_normals(V, topology, geometry=None):
    """(n,3) float64 unit vertex normals: sum of incident triangle normals weighted by area.

    Follows the polygons' winding (counter-clockwise seen from outside gives
    an outward normal). Vertices without area get a zero vector. ``geometry``
    (a :class:`~.laplace.TriangleGeometry` of ``V``) skips recomputing the triangle normals.
    """
    V = check_finite(V, topology)
    T = topology.corners_by_triangle_corner
    n = len(V)
    if geometry is None:
        X = np.ascontiguousarray(np.asarray(V, dtype=np.float64).T)
        N = np.stack(vertex_sums(X, T, ("normal",), corner_parts=topology.corner_index_by_part)["normal"], axis=1)
    else:
        face_n = np.where(geometry.valid, geometry.normal.T, 0.0)  # (3,m), one row per coordinate
        N = np.empty((n, 3))
        for c in range(3):
            N[:, c] = sum(np.bincount(T[k], weights=face_n[c], minlength=n) for k in range(3))
    length = np.sqrt(np.einsum("ij,ij->i", N, N))
    return np.divide(N, length[:, None], out=np.zeros_like(N), where=length[:, None] > 0)


def _without_coincident(values, defined, V, topology):
    """``(values, defined)`` with the vertices of triangles that have coincident vertices (an edge
    of relative length ≤ 1e-12, :func:`~.manifold.coincident_triangles`) undefined: their angles
    are meaningless (``atan2(0, 0)``), and so would the angle sum be. (Mean curvature needs no such
    step: these triangles are among its zero-area ones.)"""
    bad = coincident_vertices(V, topology)
    if bad.any():
        defined = defined & ~bad
        values = np.where(defined, values, 0.0)
    return values, defined


def mean_curvature(V, topology, area="barycentric", signed=False, rounding=None):
    """Laplace–Beltrami mean curvature ``H = ½ ‖L_B(v)‖`` (1/length): ``V: (n,3)``, returns
    ``(H (n,) float64, defined (n,) bool)``; ``area`` ``'barycentric'`` (SPEC 1.2) or ``'voronoi'``.

    ``signed=True`` gives it the sign of ``-L_B · n`` with ``n`` the vertex
    normal: positive where the surface is convex with respect to its
    outward normal (a sphere with outward normals has ``H = +1/r``).
    Undefined (0): fixed vertices (boundary, non-manifold, unused), vertices without area, and
    vertices of triangles of zero area (:func:`zero_area_triangles`: coincident or collinear
    corners, to the rounding of the positions). Such a triangle's cotangents are infinite,
    or as large as the rounding makes them: dropping its terms would leave a finite but false
    ``L_B``, keeping them a value the rounding decides (a flat T-junction vertex got ``H = 1.5``
    and, rotated so that float32 rounding moves it off the line, 4.6, instead of 0).
    ``rounding``: the positions' relative rounding (:func:`positions_rounding`; default ``V``'s
    dtype's: pass :data:`FLOAT32_ROUNDING` for float64 copies of float32 data such as Blender's).
    """
    rounding = positions_rounding(V, rounding)
    V = check_finite(V, topology)
    sums = _curvature_sums(V, topology, ("cotan", "area", "normal") if signed else ("cotan", "area"), area,
                           rounding)
    L, _, defined = _laplace_beltrami_from_sums(*sums["cotan"], sums["area"], topology)
    H = 0.5 * np.sqrt(np.einsum("ij,ij->i", L, L))
    if signed:
        # The normal's length does not change the sign: no need to normalize it.
        normal = sums["normal"]
        along = L[:, 0] * normal[0] + L[:, 1] * normal[1] + L[:, 2] * normal[2]
        H = np.where(along > 0.0, -H, H)
    # (Triangles with coincident corners are among them: an edge ≤ 1e-12 of the longest bounds
    # the double area by 1e-12 · longest², half the zero-area threshold. No second check.)
    degenerate = sums["degenerate"]
    if len(degenerate):
        defined[topology.triangles[degenerate].reshape(-1)] = False
    return np.where(defined, H, 0.0), defined


def wound_inward(V, topology, area="barycentric"):
    """True when the surface is closed (every edge has two polygons) and encloses a negative
    volume: consistently wound, but with every normal pointing in, so signed curvature is
    negative where it bulges out. ``V: (n,3)``. A mesh of several closed parts is judged by
    their total volume, as a solid: a hollow shell's inner wall, rightly wound into its cavity,
    does not make it inward (an inside-out part beside larger right ones is not found). An open
    surface has no inside (False).

    The volume is ``(1/18) Σ_v (x_v - c) · N_v`` with ``N_v`` the vertex's sum of triangle normals
    (each triangle's ``N · x`` is the same at its three corners, and ``Σ N = 0`` on a closed
    surface makes ``c``, the mean position, free to choose: it keeps the sum away from rounding).
    The normal sums are those signed mean curvature computes: free right after it.
    """
    V = check_finite(V, topology)
    if topology.n_triangles == 0 or not topology.is_closed:
        return False
    normal = _curvature_sums(V, topology, ("normal",), area, thin_used=False)["normal"]
    centre = V.mean(axis=0)
    volume = sum(float(np.dot(V[:, c] - centre[c], normal[c])) for c in range(3))
    return volume < 0.0


def part_volumes(V, topology, area="barycentric"):
    """(count,) signed volume enclosed by each edge-connected part
    (:func:`~.manifold.connected_parts`), as :func:`wound_inward` measures the whole: negative
    for a part wound inward (or a cavity's wall), 0 for a part without triangles, meaningful for
    closed parts only. ``V: (n,3)``. Free after signed mean curvature, but for the parts (kept
    with the topology)."""
    V = check_finite(V, topology)
    part, count = connected_parts(topology)
    normal = _curvature_sums(V, topology, ("normal",), area, thin_used=False)["normal"]
    size = np.maximum(np.bincount(part, minlength=count), 1)
    volume = np.zeros(count)
    for c in range(3):
        centre = np.bincount(part, weights=V[:, c], minlength=count) / size
        volume += np.bincount(part, weights=(V[:, c] - centre[part]) * normal[c], minlength=count)
    return volume / 18.0


def zero_area_triangles(V, topology, area="barycentric", rounding=None):
    """(k,) int64 ascending: the triangles of zero area at ``V: (n,3)``, whose vertices
    :func:`mean_curvature` leaves undefined: relative area ≤ :data:`~.laplace.DEGENERATE_RELATIVE_AREA`,
    or no higher over their longest edge than the rounding of their own corners,
    ``FLAT_ROUNDING · u · max |corner coordinate|`` with ``u`` the positions' relative rounding
    (``rounding``, :func:`positions_rounding`: ``2^-24`` for float32; a loose vertex or a part
    far away does not change another triangle's). Cached with the mean curvature's sums: free
    right after it."""
    rounding = positions_rounding(V, rounding)
    V = check_finite(V, topology)
    return _curvature_sums(V, topology, ("angle",), area, rounding)["degenerate"]


def gaussian_curvature(V, topology, area="barycentric", rounding=None):
    """Angle-deficit Gaussian curvature ``K = (2π - Σ_j θ_j) / A`` (1/length²): ``V: (n,3)``,
    returns ``(K (n,) float64, defined (n,) bool)``.

    ``θ_j`` are the angles at the vertex of its incident triangles, ``A`` the
    vertex area (``'barycentric'`` or ``'voronoi'``). Positive on a sphere,
    zero on a plane, negative at saddles. Undefined (0) where :func:`mean_curvature` is, except
    next to collinear triangles: their angles (0, 0 and π) and zero area are their limits, so
    the angle sum stays right. Triangles with coincident corners (``atan2(0, 0)``) undefine it.
    ``rounding``: as :func:`mean_curvature`'s; ``K`` does not depend on it (a call at the same
    positions as a mean curvature call before it shares its pass over the triangles, whatever the
    rounding; a new pass is made at this one).
    """
    rounding = positions_rounding(V, rounding)
    V = check_finite(V, topology)
    sums = _curvature_sums(V, topology, ("angle", "area"), area, rounding, thin_used=False)
    angle_sum, A = sums["angle"], sums["area"]
    defined = (A > 0.0) & ~topology.fixed_vertices
    if defined.all():  # (plain arithmetic: the masked form costs 5 ms more at 1M)
        K = np.subtract(2.0 * np.pi, angle_sum)
        K /= A
    else:
        K = np.zeros(len(A))
        K[defined] = (2.0 * np.pi - angle_sum[defined]) / A[defined]
    return _without_coincident(K, defined, V, topology)


def principal_curvatures(V, topology, area="voronoi", rounding=None):
    """``k1, k2 = H ± sqrt(max(H² - K, 0))`` (1/length) from signed ``H`` and ``K``.

    ``V: (n,3)``. Returns ``(k1 (n,) float64, k2 (n,) float64, defined (n,) bool)`` with
    ``k1 ≥ k2``, 0.0 where not defined; signs follow the winding, as signed ``H`` does (a sphere
    with outward normals: ``k1 = k2 = +1/r``). ``rounding``: as :func:`mean_curvature`'s.
    """
    rounding = positions_rounding(V, rounding)
    H, defined_h = mean_curvature(V, topology, area=area, signed=True, rounding=rounding)
    K, defined_k = gaussian_curvature(V, topology, area=area, rounding=rounding)
    root = np.sqrt(np.maximum(H * H - K, 0.0))
    defined = defined_h & defined_k
    return np.where(defined, H + root, 0.0), np.where(defined, H - root, 0.0), defined


def curvature_by_kind(V, topology, kind, area="barycentric", signed=False, rounding=None):
    """Dispatch by Blender enum ``kind`` in :data:`KINDS` (``'UNIFORM_MEAN'``: length,
    ``'MEAN'``: 1/length, ``'GAUSSIAN'``: 1/length²). ``V: (n,3)``; returns
    ``(values (n,) float64, defined (n,) bool)``. ``rounding``: as :func:`mean_curvature`'s."""
    if kind == "UNIFORM_MEAN":
        return uniform_mean_curvature(V, topology)
    if kind == "MEAN":
        return mean_curvature(V, topology, area=area, signed=signed, rounding=rounding)
    if kind == "GAUSSIAN":
        return gaussian_curvature(V, topology, area=area, rounding=rounding)
    raise ValueError(f"kind must be one of {KINDS}, not {kind!r}")


#: Rounding positions (to float32, as Blender stores them: relative rounding ``u = 2^-24``) moves
#: each coordinate by up to ``u · |x|``, which a vertex's curvature sees divided by its edge
#: length squared: a tilted plane's rounding noise reached 2.3 times ``u · max|x| / h²`` (h the
#: mean length of the vertex's edges). A vertex is flat below this many times that; times
#: ``u · |x|``, it is the length below which rounding decides a shape (zero-area triangles).
FLAT_ROUNDING = 4.0


def flat_curvedness(V, topology, rounding=None):
    """(n,) float64: per vertex, the curvedness (1/length) below which it counts as flat for
    :func:`shape_index`, ``FLAT_ROUNDING · u · max|V| / h_v²`` with ``u`` the positions'
    relative rounding (``rounding``, :func:`positions_rounding`: ``2^-24`` for float32) and
    ``h_v`` the mean length of the vertex's polygon edges (0 for a vertex without edges).

    What rounding the positions makes of a plane, wherever the mesh sits (the rounding grows
    with the coordinates, not with the mesh's size), and however dense it is (real curvature is
    measured apart from it: a sphere cap of radius 2 on a 700 × 700 float32 grid has curvedness
    0.5 and a floor of 0.04-0.05).
    """
    rounding = positions_rounding(V, rounding)
    V = check_finite(V, topology)
    n = len(V)
    e = topology.edges
    if len(e) == 0 or n == 0:
        return np.zeros(n)
    d = V[e[:, 1]] - V[e[:, 0]]
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    total = np.bincount(e.reshape(-1), weights=np.repeat(length, 2), minlength=n)
    count = topology.valence  # (its edges, each once)
    h = np.divide(total, count, out=np.zeros(n), where=count > 0)
    # (r / h) / h: h * h underflows to 0 for h below 1e-154, where r / h² is still finite
    with np.errstate(over="ignore"):  # (beyond float64, edges far below the rounding: all flat)
        per_length = np.divide(rounding_height(V, rounding), h, out=np.zeros(n), where=h > 0)
        return np.divide(per_length, h, out=per_length, where=h > 0)


def shape_index(k1, k2, defined=None, flat_below=0.0):
    """Koenderink's shape index ``S = (2/π) atan((k1 + k2) / (k1 - k2))`` in [-1, 1], ``k1 ≥ k2``
    (a pair given the other way round is swapped).

    +1 a convex cap (with outward normals), +0.5 a ridge, 0 a saddle,
    -0.5 a rut, -1 a concave cup. Umbilics (``k1 = k2``) get ±1 by the
    sign of the curvature, and 0 on a plane: also where the curvedness is
    below ``flat_below`` (1/length, a number or one per vertex; :func:`flat_curvedness`),
    where the ratio of two rounding errors would otherwise pick any shape. Dimensionless.
    ``k1, k2: (n,)``; returns ``S (n,) float64``, 0.0 where ``defined`` (n,) bool is False.
    """
    k1 = np.asarray(k1, dtype=np.float64)
    k2 = np.asarray(k2, dtype=np.float64)
    k1, k2 = np.maximum(k1, k2), np.minimum(k1, k2)  # a swapped pair is the same shape
    S = (2.0 / np.pi) * np.arctan2(k1 + k2, k1 - k2)
    # arctan2 maps umbilics (k1 - k2 = 0) to ±π/2 → ±1 and a plane (0, 0) to 0, as wanted.
    S = np.clip(S, -1.0, 1.0)
    if np.any(np.asarray(flat_below) > 0.0):
        S = np.where(curvedness(k1, k2) < flat_below, 0.0, S)
    return S if defined is None else np.where(defined, S, 0.0)


def curvedness(k1, k2, defined=None):
    """Koenderink's curvedness ``C = sqrt((k1² + k2²) / 2)`` (1/length): how strongly curved, whatever the
    shape. ``k1, k2: (n,)``; returns ``C (n,) float64``, 0.0 where ``defined`` (n,) bool is False."""
    C = np.sqrt(0.5 * (np.asarray(k1, dtype=np.float64) ** 2 + np.asarray(k2, dtype=np.float64) ** 2))
    return C if defined is None else np.where(defined, C, 0.0)
