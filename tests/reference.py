"""Independent, test-only reference implementation of SPEC section 1 (scipy.sparse).

Deliberately formulated differently from ``addon.core`` so that agreement
means something:

- geometry from *edge lengths only*: triangle area by Kahan's numerically
  stable Heron formula, corner cotangents by the law of cosines
  ``cot θ_i = (l_j² + l_k² − l_i²) / (4 A)``, corner angles by
  ``atan2(4A, l_j² + l_k² − l_i²)``, obtuse corners by ``l_i² > l_j² + l_k²``;
- operators as assembled sparse matrices (cotan matrix ``C``, graph
  adjacency ``G``, diagonal mass matrices) applied by sparse products,
  instead of per-corner scatter sums;
- connectivity (edges, boundary) from a sparse incidence count.

It handles clean manifold meshes only (no degenerate triangles); tests check
that the input meets that before comparing. Also holds a tiny OBJ reader.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = [
    "read_obj",
    "fan_triangulate",
    "Reference",
    "rel_inf",
]


def rel_inf(a, b):
    """``max |a − b| / max |b|``: the error relative to the largest reference value."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    diff = float(np.max(np.abs(a - b), initial=0.0))
    scale = float(np.max(np.abs(b), initial=0.0))
    return diff / scale if scale > 0 else diff


def read_obj(path):
    """Read ``v`` and ``f`` records of a Wavefront OBJ.

    Returns ``(V (n,3) float64, polygons list[list[int]])`` with 0-based
    indices; ``f a/b/c`` forms and negative (relative) indices are accepted.
    """
    verts = []
    polys = []
    with open(path, "r", encoding="utf-8", errors="replace") as fh:
        for line in fh:
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "v":
                verts.append([float(c) for c in parts[1:4]])
            elif parts[0] == "f":
                face = []
                for tok in parts[1:]:
                    i = int(tok.split("/")[0])
                    face.append(i - 1 if i > 0 else len(verts) + i)
                polys.append(face)
    return np.array(verts, dtype=np.float64).reshape(-1, 3), polys


def fan_triangulate(polygons):
    """Fan triangulation from each polygon's first corner, (m,3) int64 (pure Python)."""
    tris = []
    for p in polygons:
        for k in range(1, len(p) - 1):
            tris.append((p[0], p[k], p[k + 1]))
    return np.array(tris, dtype=np.int64).reshape(-1, 3)


def _kahan_heron(l0, l1, l2):
    """Triangle area from its three side lengths (Kahan's stable Heron formula)."""
    s = np.sort(np.stack((l0, l1, l2), axis=1), axis=1)[:, ::-1]
    a, b, c = s[:, 0], s[:, 1], s[:, 2]
    prod = (a + (b + c)) * (c - (a - b)) * (c + (a - b)) * (a + (b - c))
    return 0.25 * np.sqrt(np.maximum(prod, 0))


class Reference:
    """Reference operators of one mesh ``(V, polygons)``."""

    def __init__(self, V, polygons):
        self.V = np.asarray(V, dtype=np.float64)
        self.n = n = len(self.V)
        self.polygons = [list(p) for p in polygons]
        self.T = fan_triangulate(self.polygons)

        # --- connectivity from a sparse incidence count of polygon edges
        a = np.concatenate([np.asarray(p) for p in self.polygons])
        b = np.concatenate([np.roll(np.asarray(p), -1) for p in self.polygons])
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        count = sp.coo_matrix((np.ones(len(lo)), (lo, hi)), shape=(n, n)).tocsr()
        count.sum_duplicates()
        cc = count.tocoo()
        self.edge_count = cc
        bad_edge = cc.data != 2
        self.fixed = np.zeros(n, dtype=bool)
        self.fixed[cc.row[bad_edge]] = True
        self.fixed[cc.col[bad_edge]] = True
        used = np.zeros(n, dtype=bool)
        used[a] = True
        self.fixed |= ~used
        adj = sp.coo_matrix((np.ones(len(cc.row)), (cc.row, cc.col)), shape=(n, n))
        self.G = (adj + adj.T).tocsr()  # graph adjacency (polygon edges only)
        self.G.data[:] = 1.0
        self.degree = np.asarray(self.G.sum(axis=1)).ravel()

    # --- per-state geometry --------------------------------------------------------

    def _lengths(self, X):
        """Squared edge lengths opposite corners 0, 1, 2."""
        T = self.T
        Xl = np.asarray(X, dtype=np.longdouble)
        p0, p1, p2 = Xl[T[:, 0]], Xl[T[:, 1]], Xl[T[:, 2]]
        s0 = ((p1 - p2) ** 2).sum(axis=1)  # squared length opposite corner 0
        s1 = ((p2 - p0) ** 2).sum(axis=1)
        s2 = ((p0 - p1) ** 2).sum(axis=1)
        return s0, s1, s2

    def triangle_terms(self, X):
        """``(area (m,), cot (m,3), angle (m,3), sq (m,3))`` from edge lengths, float64.

        Evaluated in extended precision (``np.longdouble``) and rounded at the
        end: edge lengths determine a near-flat "cap" triangle (an angle close
        to 180°, which the bunny has) only poorly, and in plain float64 the
        length-based formulas would lose ~1e-9 there.
        """
        s0, s1, s2 = self._lengths(X)
        area = _kahan_heron(np.sqrt(s0), np.sqrt(s1), np.sqrt(s2))
        sq = np.stack((s0, s1, s2), axis=1)
        num = np.stack(
            (sq[:, 1] + sq[:, 2] - sq[:, 0], sq[:, 2] + sq[:, 0] - sq[:, 1], sq[:, 0] + sq[:, 1] - sq[:, 2]),
            axis=1,
        )
        cot = num / (4.0 * area[:, None])
        angle = np.arctan2(4.0 * area[:, None], num)
        f8 = np.float64
        return area.astype(f8), cot.astype(f8), angle.astype(f8), sq.astype(f8)

    def cotan_matrix(self, X):
        """Sparse symmetric ``C`` with ``C[i,j] = cot α_ij + cot β_ij`` (off-diagonal only)."""
        T = self.T
        _, cot, _, _ = self.triangle_terms(X)
        # edge (1,2) is opposite corner 0, etc.
        rows = np.concatenate((T[:, 1], T[:, 2], T[:, 0]))
        cols = np.concatenate((T[:, 2], T[:, 0], T[:, 1]))
        vals = np.concatenate((cot[:, 0], cot[:, 1], cot[:, 2]))
        C = sp.coo_matrix((vals, (rows, cols)), shape=(self.n, self.n))
        return (C + C.T).tocsr()

    def cotan_apply(self, X):
        """``(Σ_j w_ij (x_j − x_i) (n,3), Σ_j w_ij (n,))`` as ``−Bᵀ diag(w) B X``.

        ``B`` is the signed edge–vertex incidence matrix of the triangulation's
        edges, so the differences ``x_j − x_i`` are formed once per edge (no
        cancellation from ``C X − diag(C 1) X``).
        """
        C = sp.triu(self.cotan_matrix(X), k=1).tocoo()
        m = len(C.data)
        e = np.arange(m)
        B = sp.coo_matrix(
            (np.concatenate((-np.ones(m), np.ones(m))), (np.concatenate((e, e)), np.concatenate((C.row, C.col)))),
            shape=(m, self.n),
        ).tocsr()
        D = B @ X  # x_j − x_i per edge
        LX = -(B.T @ (C.data[:, None] * D))
        W = np.asarray(self.cotan_matrix(X).sum(axis=1)).ravel()
        return LX, W

    def mass(self, X, area="barycentric"):
        """Diagonal of the mass matrix (vertex areas), (n,)."""
        T = self.T
        A, cot, _, sq = self.triangle_terms(X)
        if area == "barycentric":
            per = np.repeat(A[:, None] / 3.0, 3, axis=1)
        elif area == "voronoi":
            # corner i: (l_k² cot_k + l_j² cot_j) / 8, with l_j opposite corner j
            vor = np.empty_like(cot)
            for i in range(3):
                j, k = (i + 1) % 3, (i + 2) % 3
                vor[:, i] = (sq[:, j] * cot[:, j] + sq[:, k] * cot[:, k]) / 8.0
            obtuse_at = np.stack(
                [sq[:, i] > sq[:, (i + 1) % 3] + sq[:, (i + 2) % 3] for i in range(3)], axis=1
            )
            obtuse = obtuse_at.any(axis=1)
            per = np.where(obtuse[:, None], np.where(obtuse_at, A[:, None] / 2.0, A[:, None] / 4.0), vor)
        else:
            raise ValueError(area)
        M = sp.coo_matrix(
            (per.ravel(), (T.ravel(), T.ravel())), shape=(self.n, self.n)
        ).tocsr()
        return M.diagonal()

    # --- quantities of SPEC section 1 ------------------------------------------------

    def uniform_laplacian(self, X):
        deg = np.where(self.degree > 0, self.degree, 1.0)
        return (self.G @ X) / deg[:, None] - X

    def H_uniform(self, X):
        L = self.uniform_laplacian(X)
        return np.where(self.fixed, 0.0, 0.5 * np.linalg.norm(L, axis=1))

    def laplace_beltrami(self, X, area="barycentric"):
        LX, _ = self.cotan_apply(X)
        M = self.mass(X, area)
        return LX / (2.0 * M[:, None])

    def vertex_normals(self, X):
        T = self.T
        fn = np.cross(X[T[:, 1]] - X[T[:, 0]], X[T[:, 2]] - X[T[:, 0]])
        N = np.zeros_like(X)
        for k in range(3):
            np.add.at(N, T[:, k], fn)
        return N / np.linalg.norm(N, axis=1, keepdims=True)

    def H(self, X, area="barycentric", signed=False):
        L = self.laplace_beltrami(X, area)
        H = 0.5 * np.linalg.norm(L, axis=1)
        if signed:
            H = -np.sign((L * self.vertex_normals(X)).sum(axis=1)) * H
        return np.where(self.fixed, 0.0, H)

    def K(self, X, area="barycentric"):
        T = self.T
        _, _, angle, _ = self.triangle_terms(X)
        S = sp.coo_matrix(
            (angle.ravel(), (T.ravel(), np.zeros(T.size, dtype=np.int64))), shape=(self.n, 1)
        ).toarray().ravel()
        K = (2.0 * np.pi - S) / self.mass(X, area)
        return np.where(self.fixed, 0.0, K)

    def smooth_uniform_step(self, X, step=0.5):
        move = ~self.fixed
        out = X.copy()
        out[move] += step * self.uniform_laplacian(X)[move]
        return out

    def smooth_cotan_step(self, X, step=0.5):
        D, W = self.cotan_apply(X)
        move = ~self.fixed & (W > 0)
        out = X.copy()
        out[move] += step * D[move] / W[move, None]
        return out

    def smooth(self, X, method, iterations, step=0.5):
        stepper = self.smooth_uniform_step if method == "UNIFORM" else self.smooth_cotan_step
        for _ in range(iterations):
            X = stepper(X, step)
        return X

    def enhance(self, X, method, iterations, alpha, step=0.5):
        Y = self.smooth(X, method, iterations, step)
        return Y + alpha * (X - Y)
