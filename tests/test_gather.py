"""addon.core.gather: chunked pull sums equal plain per-owner sums, in any chunking and thread split;
the plan-order blend equals its formula."""

import numpy as np
import pytest

from addon.core import parallel
from addon.core.gather import ConsecutivePlan, GatherPlan, items_by_owner, owner_tables, plan_order


def test_items_by_owner_lists_each_owner_in_order():
    owners = np.array([2, 0, 2, 1, 0, 2])
    np.testing.assert_array_equal(items_by_owner(owners, 3), [1, 4, 3, 0, 2, 5])


@pytest.mark.parametrize("chunk", [1, 5, 16384])
@pytest.mark.parametrize("parts", [1, 3])
def test_sums_match_bincount(chunk, parts, monkeypatch):
    monkeypatch.setattr(parallel, "THREADS", 2)
    rng = np.random.default_rng(7)
    n, k = 50, 400
    owners = rng.integers(0, n - 3, k)  # the last vertices own nothing
    table = rng.normal(size=(k, 4))
    plan = GatherPlan(np.bincount(owners, minlength=n), items_by_owner(owners, n), chunk_rows=chunk)
    out = np.full((n, 4), np.nan)
    assert plan.sums(table, out, parts=parts) is out
    expected = np.stack([np.bincount(owners, weights=table[:, c], minlength=n) for c in range(4)], axis=1)
    owned = np.bincount(owners, minlength=n) > 0
    assert plan.n_owners == owned.sum()
    np.testing.assert_allclose(out[owned], expected[owned], rtol=1e-13, atol=1e-13)
    assert np.isnan(out[~owned]).all()  # never visited
    # The same table stored row by row: the same sums (numpy may add a long run pairwise).
    by_row = np.full((4, n), np.nan)
    assert plan.sums_by_row(np.ascontiguousarray(table.T), by_row, parts=parts) is by_row
    np.testing.assert_allclose(by_row.T[owned], expected[owned], rtol=1e-13, atol=1e-13)
    assert np.isnan(by_row.T[~owned]).all()


@pytest.mark.parametrize("members", ["consecutive", "shuffled", "gapped"])
def test_sums_by_row_of_consecutive_and_scattered_owners(members):
    """Chunks whose owners are consecutive and ascending are written as one slice (straight from
    the reduction), others by index: the same sums either way, other rows left as they were."""
    rng = np.random.default_rng(3)
    n, d = 40, 3
    owners = np.arange(n)
    if members == "shuffled":
        owners = rng.permutation(n)  # every value of the range, but not ascending
    elif members == "gapped":
        owners = np.arange(0, 2 * n, 2)
    items = rng.permutation(d * len(owners)).reshape(d, len(owners))
    plan = GatherPlan.from_tables([(owners, items)], chunk_rows=d * 8)
    slices = [isinstance(t, slice) for t in plan.targets]
    assert all(slices) if members == "consecutive" else not any(slices)
    table = rng.normal(size=(4, d * len(owners)))
    out = np.full((4, 2 * n), np.nan)
    assert plan.sums_by_row(table, out, parts=2) is out
    expected = np.full((4, 2 * n), np.nan)
    expected[:, owners] = table[:, items].sum(axis=1)
    np.testing.assert_allclose(out, expected, rtol=1e-14, atol=1e-14)  # (NaN where unowned in both)


def test_a_vertex_of_very_high_valence(monkeypatch):
    """One owner with 5,000 items (a fan center) and many with 1: one chunk each way, exact sums."""
    owners = np.concatenate((np.zeros(5000, dtype=np.int64), np.arange(1, 301)))
    table = np.random.default_rng(2).normal(size=(len(owners), 3))
    plan = GatherPlan(np.bincount(owners), items_by_owner(owners, 301), chunk_rows=64)
    out = plan.sums(table, np.zeros((301, 3)))
    np.testing.assert_allclose(out[0], table[:5000].sum(axis=0), rtol=1e-12)
    np.testing.assert_array_equal(out[1:], table[5000:])


def _random_neighbours(rng, n, k):
    """``(owner, item)`` pairs: ``k`` random items (vertex ids) of owners ``0..n-4`` (the last three
    vertices own nothing, as isolated vertices)."""
    return rng.integers(0, n - 3, k), rng.integers(0, n, k)


@pytest.mark.parametrize("chunk", [1, 5, 16384])
@pytest.mark.parametrize("parts", [1, 3])
def test_blend_in_plan_order_matches_the_formula(chunk, parts, monkeypatch):
    """``out = own·x + of_sum·Σ x_j`` per vertex, in plan order; vertices without items get
    ``own·x``; the same bits for any thread split."""
    monkeypatch.setattr(parallel, "THREADS", 2)
    rng = np.random.default_rng(11)
    n, k = 60, 500
    owners, items = _random_neighbours(rng, n, k)
    order_of_items = items_by_owner(owners, n)
    tables = owner_tables(np.bincount(owners, minlength=n), items[order_of_items])
    order, rank = plan_order([members for members, _ in tables], n)
    assert sorted(order) == list(range(n)) and np.all(rank[order] == np.arange(n))
    plan = ConsecutivePlan([(members, rank[rows]) for members, rows in tables], order, rank, chunk_rows=chunk)
    assert plan.n_owners == len(np.unique(owners)) and plan.n_items == k
    X = rng.normal(size=(n, 3))
    own, of_sum = rng.normal(size=(n, 1)), rng.normal(size=(n, 1))
    sums = np.stack([np.bincount(owners, weights=X[items, c], minlength=n) for c in range(3)], axis=1)
    expected = own * X + of_sum * sums
    X_plan = plan.to_plan_order(X)
    out = plan.blend(X_plan, own[order], of_sum[order], np.full((n, 3), np.nan), parts=parts)
    np.testing.assert_allclose(plan.from_plan_order(out), expected, rtol=1e-13, atol=1e-13)
    np.testing.assert_array_equal(plan.from_plan_order(X_plan), X)
    # Scalars for a coefficient, and no dependence on the split.
    single = plan.blend(X_plan, -1.0, of_sum[order], np.empty((n, 3)), parts=1)
    np.testing.assert_array_equal(plan.blend(X_plan, -1.0, of_sum[order], np.empty((n, 3)), parts=parts), single)
    np.testing.assert_allclose(plan.from_plan_order(single), of_sum * sums - X, rtol=1e-13, atol=1e-13)
