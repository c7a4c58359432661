"""addon.core.symmetry: mirror partners by position, against a brute-force nearest-neighbor search."""

import numpy as np
import pytest

from addon.core.primitives import icosphere
from addon.core.symmetry import MIRROR_TOLERANCE, mirror_partners


def brute_force(V, sources, axis, tolerance):
    images = V[sources].copy()
    images[:, axis] *= -1
    d = np.linalg.norm(V[None, :, :] - images[:, None, :], axis=2)  # (k, n)
    nearest = np.argmin(d, axis=1)  # (ties: lowest index, as argmin)
    ok = (d[np.arange(len(sources)), nearest] <= tolerance) & (nearest != sources)
    return np.where(ok, nearest, -1)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_partners_of_a_symmetric_sphere_with_noise_below_the_tolerance(axis):
    V, _ = icosphere(3)
    rng = np.random.default_rng(axis)
    V = V + rng.uniform(-0.4, 0.4, V.shape) * MIRROR_TOLERANCE / np.sqrt(3)
    sources = np.arange(len(V))
    partners = mirror_partners(V, sources, axis)
    np.testing.assert_array_equal(partners, brute_force(V, sources, axis, MIRROR_TOLERANCE))
    on_plane = np.abs(V[:, axis]) < 0.5 * MIRROR_TOLERANCE
    assert (partners[on_plane] == -1).all()  # (a vertex on the plane is its own image)
    paired = partners >= 0
    assert paired.sum() == len(V) - on_plane.sum()
    np.testing.assert_array_equal(partners[partners[paired]], sources[paired])  # partners of partners


def test_no_partner_beyond_the_tolerance_and_the_nearest_among_several():
    V = np.array([[1.0, 0, 0], [-1.0, 0, 0], [-1.0 - 3e-5, 0, 0], [2.0, 5, 5], [-2.0, 5, 5 + 1e-5],
                  [-2.0, 5, 5 - 5e-6], [0.0, 1, 1], [7.0, 7, 7]])
    sources = np.array([0, 3, 6, 7])
    np.testing.assert_array_equal(mirror_partners(V, sources), [1, 5, -1, -1])
    np.testing.assert_array_equal(mirror_partners(V, sources), brute_force(V, sources, 0, MIRROR_TOLERANCE))


def test_random_clouds_and_scales_match_brute_force():
    rng = np.random.default_rng(7)
    tolerance = 3e-5
    for scale in (1e-3, 1.0, 1e4):
        half = rng.uniform(0.1, 1.0, (3000, 3)) * scale
        # Images up to 1.2 tolerances away: inside and beyond, across the search grid's cell faces.
        noise = rng.normal(size=half.shape)
        noise *= rng.uniform(0, 1.2 * tolerance, (len(half), 1)) / np.linalg.norm(noise, axis=1, keepdims=True)
        V = np.concatenate((half, half * (-1, 1, 1) + noise, rng.uniform(-1, 1, (50, 3)) * scale))
        sources = rng.choice(len(V), 2000, replace=False)
        partners = mirror_partners(V, sources, 0, tolerance)
        np.testing.assert_array_equal(partners, brute_force(V, sources, 0, tolerance))
        assert 0.3 * len(sources) < (partners >= 0).sum() < len(sources)


def test_empty_inputs():
    assert len(mirror_partners(np.zeros((0, 3)), [])) == 0
    np.testing.assert_array_equal(mirror_partners(np.zeros((0, 3)), np.zeros(0, int)), [])
    np.testing.assert_array_equal(mirror_partners(np.ones((3, 3)), []), [])
    np.testing.assert_array_equal(mirror_partners(np.zeros((1, 3)), [0]), [-1])


def test_exactly_mirrored_models_with_duplicates_and_the_plane():
    """A mirrored model's partners are exact (found by coordinates); duplicates take the lowest
    index, vertices on the plane (x = 0 or -0.0) have none, and the rest go by distance."""
    rng = np.random.default_rng(3)
    half = rng.uniform(0.1, 1.0, (500, 3))
    plane = np.column_stack((np.zeros(20), rng.uniform(0, 1, (20, 2))))
    plane[::2, 0] = -0.0
    V = np.concatenate((half, half * (-1, 1, 1), half[:50] * (-1, 1, 1), plane, plane[:5],
                        half[50:80] * (-1, 1, 1) + 5e-6))
    sources = np.arange(len(V))
    partners = mirror_partners(V, sources)
    np.testing.assert_array_equal(partners, brute_force(V, sources, 0, MIRROR_TOLERANCE))
    np.testing.assert_array_equal(partners[:500], np.arange(500, 1000))  # (not the later duplicates)


def test_a_far_stray_vertex_does_not_crowd_the_search():
    """The search cells do not grow with the mesh's extent: one loose vertex far away used to put
    the whole mesh into a few cells (0.16 G candidate pairs for 40k vertices, then MemoryError)."""
    V, _ = icosphere(6)
    V = V + np.random.default_rng(4).uniform(-0.3, 0.3, V.shape) * MIRROR_TOLERANCE / np.sqrt(3)
    alone = mirror_partners(V, np.arange(len(V)))
    for far in (1e6, 1e7, -1e12, 1e16, 1.7e38):
        with_stray = mirror_partners(np.vstack((V, [[far, 0.0, 0.0]])), np.arange(len(V) + 1))
        np.testing.assert_array_equal(with_stray[:-1], alone)
        assert with_stray[-1] == -1
    assert (alone >= 0).sum() > 0.9 * len(V)


def test_vertices_beyond_the_grid_pair_exactly_or_not_at_all():
    V = np.array([[1e20, 5.0, 0], [-1e20, 5.0, 0], [3e38, 1.0, 2.0], [-3e38, 1.0, 2.0], [1e12, 0, 0],
                  [-1e12 - 1e-5, 0, 0], [1.0, 0, 0], [-1.0 + 1e-5, 0, 0]])
    np.testing.assert_array_equal(mirror_partners(V, np.arange(len(V))), [1, 0, 3, 2, 5, 4, 7, 6])


def test_arguments_that_do_not_fit_are_refused_clearly():
    # A source of -1 wrapped to the last vertex; a negative or NaN tolerance found nothing and an
    # infinite one hashed every vertex into one cell; axis=3 or (n,2) positions: a bare IndexError.
    V = np.array([[1.0, 0, 0], [-1.0 - 1e-6, 0, 0], [0.5, 1, 0], [3.0, 3, 3]])
    assert mirror_partners(V, [0]).tolist() == [1]
    for sources, bad in (([-1], -1), ([0, 4], 4)):
        with pytest.raises(ValueError, match=rf"^source vertex {bad} is outside the 4 vertices \(indices 0 to 3\)$"):
            mirror_partners(V, sources)
    for tolerance in (-1.0, np.nan, np.inf):
        with pytest.raises(ValueError, match=rf"^tolerance must be a finite distance of 0 or more, not {tolerance}$"):
            mirror_partners(V, [0], tolerance=tolerance)
    assert mirror_partners(V, [0], tolerance=0.0).tolist() == [-1]  # exact images only
    with pytest.raises(ValueError, match=r"^axis must be 0, 1 or 2 \(x, y or z\), not 3$"):
        mirror_partners(V, [0], axis=3)
    with pytest.raises(TypeError, match=r"^axis must be 0, 1 or 2 \(x, y or z\), not True$"):
        mirror_partners(V, [0], axis=True)
    with pytest.raises(ValueError, match=r"^positions must have shape \(n,3\), not \(4, 2\)$"):
        mirror_partners(V[:, :2], [0])
    with pytest.raises(ValueError, match=r"^sources must hold whole vertex indices, not values like 0.5$"):
        mirror_partners(V, [0.5])
    W = V.copy()
    W[1, 1] = np.nan  # no partner, nobody's partner
    assert mirror_partners(W, [0, 1]).tolist() == [-1, -1]
