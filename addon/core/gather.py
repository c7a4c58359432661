"""Per-vertex sums by gathering ("pull") instead of scattering with ``np.bincount`` ("push").

Smoothing evaluates the same sums over the same connectivity every iteration: each vertex
adds up rows of a table (its neighbors' positions for the uniform Laplacian, its corners'
cotan terms for Laplace–Beltrami). A :class:`GatherPlan`, built once per topology, lists
each vertex's items; vertices with the same number ``d`` of items are taken a chunk at a time,
their items' rows gathered with one ``np.take`` (all columns of a row at once) and added as
``d`` contiguous slices in the CPU cache. At 1M vertices that is 2–3x faster than one
``bincount`` per column, whose scattered read-modify-writes miss the cache.

The sums do not depend on how chunks are spread over threads: every chunk writes its own
vertices, so results are identical on any number of cores.
"""

from __future__ import annotations

import numpy as np

from .parallel import map_parts

__all__ = ["ConsecutivePlan", "GatherPlan", "cut_into_chunks", "items_by_owner", "owner_tables", "plan_order"]

#: Gathered rows per chunk (a few hundred KB of scratch: stays in the CPU cache).
CHUNK_ROWS = 16384


def items_by_owner(owners, n):
    """Indices ``0..len(owners)-1`` listed owner by owner (ascending within an owner): ``(k,) int64``.

    ``owners: (k,) int`` in ``[0, n)``. One sort of packed (owner, index) keys.
    """
    owners = np.asarray(owners, dtype=np.int64).reshape(-1)
    k = len(owners)
    bits = max(int(k).bit_length(), 1)
    if int(max(n, 1)).bit_length() + bits <= 63:
        packed = owners << np.int64(bits)
        packed |= np.arange(k, dtype=np.int64)
        packed.sort()
        packed &= np.int64((1 << bits) - 1)
        return packed
    return np.argsort(owners, kind="stable")


def owner_tables(counts, items):
    """``items`` listed owner by owner, regrouped by item count: a list of ``(members (k,), rows
    (d,k))`` int64, one per count ``d`` above 0, rank by rank (``rows[r, j]`` is the ``r``-th item
    of owner ``members[j]``). ``counts: (n,) int``; owners with no item are left out."""
    counts = np.asarray(counts, dtype=np.int64)
    items = np.asarray(items, dtype=np.int64)
    first = np.cumsum(counts) - counts
    tables = []
    # The distinct counts above 0, by bincount (np.unique hashes all n of them: 10x slower).
    for d in (np.flatnonzero(np.bincount(counts, minlength=1)[1:]) + 1).tolist():
        members = np.flatnonzero(counts == d)
        tables.append((members, items[np.arange(d, dtype=np.int64)[:, None] + first[members]]))
    return tables


def cut_into_chunks(tables, chunk_rows):
    """``(members (k,), rows (d,k))`` tables cut into chunks of about ``chunk_rows`` rows:
    a list of ``(d, members (k,), rows (d*k,))``, the rows listed rank by rank, tables and
    members in the order given."""
    chunks = []
    for members, rows in tables:
        d, count = rows.shape
        if count == 0:
            continue
        k = max(1, chunk_rows // d)
        # Every full chunk's rows in one copy (one per chunk cost a Python loop of hundreds
        # of small copies at 1M vertices).
        full = count // k
        ranked = np.ascontiguousarray(rows[:, :full * k].reshape(d, full, k).transpose(1, 0, 2)).reshape(full, d * k)
        chunks += [(d, members[i * k:(i + 1) * k], ranked[i]) for i in range(full)]
        if full * k < count:
            chunks.append((d, members[full * k:], np.ascontiguousarray(rows[:, full * k:]).reshape(-1)))
    return chunks


class GatherPlan:
    """Which rows each owner (vertex) sums, arranged for chunked gathers.

    ``counts: (n,) int`` items per owner; ``items: (Σ counts,) int`` the row indices, listed owner
    by owner. Owners with no item are left out (their sums are never visited).
    :meth:`from_tables` builds the same from tables already grouped by count.
    """

    def __init__(self, counts, items, chunk_rows=None):
        self._cut_into_chunks(owner_tables(counts, items), chunk_rows or CHUNK_ROWS)

    @classmethod
    def from_tables(cls, tables, chunk_rows=None):
        """A plan from ``(members (k,), rows (d,k))`` tables as :func:`owner_tables` gives them;
        every owner in at most one table, tables of the same ``d`` allowed."""
        plan = cls.__new__(cls)
        plan._cut_into_chunks(tables, chunk_rows or CHUNK_ROWS)
        return plan

    @classmethod
    def from_chunks(cls, chunks):
        """A plan of ``(d, members (k,), rows (d*k,))`` chunks as :func:`cut_into_chunks` gives
        them (e.g. another plan's, its owners renumbered)."""
        plan = cls.__new__(cls)
        plan._set_chunks(chunks)
        return plan

    def _cut_into_chunks(self, tables, chunk_rows):
        self._set_chunks(cut_into_chunks(tables, chunk_rows))

    def _set_chunks(self, chunks):
        self.chunks = chunks  # (d, members (k,), rows (d*k,))
        # Where a chunk's owners are consecutive, its sums are written as one slice: straight
        # from the reduction, no scattered copy.
        self.targets = [_as_slice(members) for _, members, _ in self.chunks]
        self.max_rows = max((len(rows) for _, _, rows in self.chunks), default=0)
        self.max_members = max((len(m) for _, m, _ in self.chunks), default=0)
        self.n_owners = sum(len(m) for _, m, _ in self.chunks)  # owners whose sums are written

    def sums(self, table, out, parts=1):
        """``out[v] = Σ table[rows of v]`` for every owner ``v`` with items; ``table: (R,w)``,
        ``out: (n,w)`` float64 (rows of owners without items are left as they are).

        ``parts > 1`` spreads the chunks over threads (each writes only its owners' rows).
        """
        width = table.shape[1]
        bounds = [len(self.chunks) * p // parts for p in range(parts + 1)]

        def run(p):
            gathered = np.empty((self.max_rows, width))
            total = np.empty(self.max_members * width)
            for d, members, rows in self.chunks[bounds[p]:bounds[p + 1]]:
                size = len(members) * width
                g = np.take(table, rows, axis=0, out=gathered[:len(rows)], mode="clip").reshape(d, size)
                # Rank by rank, each a contiguous run (one call for any d; sequential, like a loop).
                s = np.add.reduce(g, axis=0, out=total[:size])
                out[members] = s.reshape(-1, width)

        map_parts(run, range(parts))
        return out

    def sums_by_row(self, table, out, parts=1, apply=None):
        """:meth:`sums` of a table stored row by row: ``table: (w,R)``, ``out: (w,n)`` float64.

        For tables the kernels fill row by row (contiguous writes). Each chunk gathers its rows
        of every table row in one ``np.take`` and adds them in one reduction, straight into
        ``out`` where its owners are consecutive (a gather, a reduction and a scattered copy per
        table row made the Laplace–Beltrami gather 1.5x slower at 1M vertices on two threads,
        which take turns for the GIL between numpy calls).

        ``apply(owners, sums)``, if given, gets each chunk's sums ``(w,k)`` instead of ``out``
        (which may then be None), ``owners`` a slice where they are consecutive (else their
        (k,) indices), while the sums are in the CPU cache; chunks run concurrently when
        ``parts > 1``, so ``apply`` may write only its owners' rows of anything.
        """
        width = table.shape[0]
        bounds = [len(self.chunks) * p // parts for p in range(parts + 1)]

        def run(p):
            gathered = np.empty(width * self.max_rows)
            total = np.empty(width * self.max_members)
            for (d, members, rows), target in zip(self.chunks[bounds[p]:bounds[p + 1]],
                                                  self.targets[bounds[p]:bounds[p + 1]]):
                k = len(members)
                g = table.take(rows, axis=1, out=gathered[:width * len(rows)].reshape(width, len(rows)),
                               mode="clip").reshape(width, d, k)
                if apply is not None:
                    apply(target, np.add.reduce(g, axis=1, out=total[:width * k].reshape(width, k)))
                elif isinstance(target, slice):
                    np.add.reduce(g, axis=1, out=out[:, target])
                else:
                    out[:, target] = np.add.reduce(g, axis=1, out=total[:width * k].reshape(width, k))

        map_parts(run, range(parts))
        return out


def _as_slice(members):
    """``members`` ((k,) int64) as the slice they fill if they are consecutive and ascending, else as is."""
    if len(members) and bool((np.diff(members) == 1).all()):
        return slice(int(members[0]), int(members[-1]) + 1)
    return members


def plan_order(members, n):
    """``(order, rank)``, both ``(n,) int64``: the vertices renumbered so that the owners of
    ``members`` (a list of ``(k,)`` arrays, every owner in at most one) come first, array by
    array, then every other vertex. ``order[i]`` is the vertex at plan position ``i``,
    ``rank`` its inverse."""
    owners = np.concatenate(members) if members else np.empty(0, dtype=np.int64)
    others = np.ones(n, dtype=bool)
    others[owners] = False
    order = np.concatenate((owners, np.flatnonzero(others))).astype(np.int64, copy=False)
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n, dtype=np.int64)
    return order, rank


class ConsecutivePlan:
    """A plan whose items are rows of the owners themselves (each vertex sums its neighbors'
    positions), on vertices renumbered so that every chunk's owners are consecutive: *plan
    order* (:func:`plan_order`).

    An iteration keeps its positions in plan order (:meth:`to_plan_order`,
    :meth:`from_plan_order`, once per call) and does its whole update ``x' = a·x + b·Σ x_j`` while
    a chunk is in the CPU cache (:meth:`blend`): the chunk's own rows are one slice read and one
    slice written, instead of a gather and a scatter per chunk plus four passes over all
    vertices for the division, subtraction, scaling and addition.

    ``tables``: ``(members (k,), rows (d,k))`` as :func:`owner_tables` gives, the members as
    vertex ids and the rows already in plan order; ``order, rank`` from :func:`plan_order` of
    the tables' members. ``n_owners``: how many vertices have items (plan positions
    ``0..n_owners-1``); ``n_items``: how many items they have in all.
    """

    def __init__(self, tables, order, rank, chunk_rows=None):
        self.order, self.rank = order, rank
        self.chunks = []  # (d, start, stop, rows (d*k,) in plan order, rank by rank)
        self.n_owners = 0
        for d, members, rows in cut_into_chunks(tables, chunk_rows or CHUNK_ROWS):
            self.chunks.append((d, self.n_owners, self.n_owners + len(members), rows))
            self.n_owners += len(members)
        self.max_rows = max((len(rows) for *_, rows in self.chunks), default=0)
        self.max_members = max((stop - start for _, start, stop, _ in self.chunks), default=0)
        self.n_items = sum(len(rows) for *_, rows in self.chunks)

    def to_plan_order(self, V, out=None):
        """``V: (n,w)`` rows in plan order (a copy)."""
        return np.take(V, self.order, axis=0, out=out, mode="clip")

    def from_plan_order(self, X, out=None):
        """``X: (n,w)`` in plan order back in vertex order (a copy)."""
        return np.take(X, self.rank, axis=0, out=out, mode="clip")

    def blend(self, X, own, of_sum, out, parts=1):
        """``out[i] = own[i]·X[i] + of_sum[i]·Σ_j X[j]`` over the items ``j`` of every row ``i``
        (vertices without items: ``own[i]·X[i]``), all in plan order.

        ``X, out: (n,w)`` float64, distinct arrays; ``own, of_sum``: ``(n,1)`` float64 in plan
        order, or scalars. ``parts > 1`` spreads the chunks over threads (each writes only its
        own rows: the result does not depend on ``parts``). Returns ``out``.
        """
        width = X.shape[1]
        bounds = [len(self.chunks) * p // parts for p in range(parts + 1)]

        def rows_of(coefficient, start, stop):
            return coefficient if np.ndim(coefficient) == 0 else coefficient[start:stop]

        def run(p):
            gathered = np.empty((self.max_rows, width))
            total = np.empty((self.max_members, width))
            scaled = np.empty((self.max_members, width))
            for d, start, stop, rows in self.chunks[bounds[p]:bounds[p + 1]]:
                k = stop - start
                g = np.take(X, rows, axis=0, out=gathered[:len(rows)], mode="clip").reshape(d, k * width)
                s = np.add.reduce(g, axis=0, out=total[:k].reshape(-1)).reshape(k, width)
                s *= rows_of(of_sum, start, stop)
                mine = np.multiply(X[start:stop], rows_of(own, start, stop), out=scaled[:k])
                np.add(s, mine, out=out[start:stop])

        map_parts(run, range(parts))
        tail = slice(self.n_owners, len(X))
        np.multiply(X[tail], rows_of(own, tail.start, tail.stop), out=out[tail])
        return out
