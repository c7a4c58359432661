"""Per-vertex sums by gathering ("pull") instead of scattering with ``np.bincount`` ("push").

Smoothing evaluates the same sums over the same connectivity every iteration: each vertex
adds up rows of a table (its neighbours' positions for the uniform Laplacian, its corners'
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

__all__ = ["GatherPlan", "items_by_owner", "owner_tables"]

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

    def _cut_into_chunks(self, tables, chunk_rows):
        self.chunks = []  # (d, members (k,), rows (d*k,)): rows listed rank by rank
        for members, rows in tables:
            d, count = rows.shape
            if count == 0:
                continue
            k = max(1, chunk_rows // d)
            # Every full chunk's rows in one copy (one per chunk cost a Python loop of hundreds
            # of small copies at 1M vertices).
            full = count // k
            ranked = np.ascontiguousarray(rows[:, :full * k].reshape(d, full, k).transpose(1, 0, 2)).reshape(full, d * k)
            self.chunks += [(d, members[i * k:(i + 1) * k], ranked[i]) for i in range(full)]
            if full * k < count:
                self.chunks.append((d, members[full * k:], np.ascontiguousarray(rows[:, full * k:]).reshape(-1)))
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

    def sums_by_row(self, table, out, parts=1):
        """:meth:`sums` of a table stored row by row: ``table: (w,R)``, ``out: (w,n)`` float64.

        For tables the kernels fill row by row (contiguous writes): each row is gathered on its
        own (more cache lines touched than one ``(R,w)`` row, but no transposing write).
        """
        width = table.shape[0]
        bounds = [len(self.chunks) * p // parts for p in range(parts + 1)]

        def run(p):
            gathered = np.empty(self.max_rows)
            for d, members, rows in self.chunks[bounds[p]:bounds[p + 1]]:
                g = gathered[:len(rows)].reshape(d, len(members))
                for r in range(width):
                    np.take(table[r], rows, out=g.reshape(-1), mode="clip")
                    out[r][members] = np.add.reduce(g, axis=0)

        map_parts(run, range(parts))
        return out
