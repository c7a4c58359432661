"""Values to colors: the exercise's percentile clamp, diverging maps centered on zero, the noise floor."""

import numpy as np
import pytest

from addon.core.colormap import (COLORMAPS, SPARK_BLOCKS, UNDEFINED_SRGB, color_range, map_colors, sorted_defined,
                                 sparkline, srgb_to_linear)


def test_percentile_range_is_the_exercise_clamp():
    values = np.arange(1001, dtype=float)  # 0 … 1000
    assert color_range(values) == (pytest.approx(50.0), pytest.approx(950.0))
    assert color_range(values, percentile=0) == (0.0, 1000.0)
    defined = values < 500
    assert color_range(values, defined) == (pytest.approx(np.percentile(values[:500], 5)),
                                            pytest.approx(np.percentile(values[:500], 95)))


def test_diverging_range_is_symmetric_about_zero():
    values = np.linspace(-1.0, 3.0, 401)
    lo, hi = color_range(values, diverging=True)
    assert lo == -hi and hi == pytest.approx(np.percentile(values, 95))
    assert color_range(values, mode="MANUAL", manual=(2.0, -1.0)) == (-1.0, 2.0)


def test_a_manual_range_is_used_as_given_on_a_diverging_map():
    # "Clamp to a fixed minimum and maximum": the Min typed in is not replaced by -Max.
    values = np.linspace(-1.0, 3.0, 401)
    assert color_range(values, mode="MANUAL", manual=(0.9, 1.1), diverging=True) == (0.9, 1.1)
    assert color_range(values, mode="MANUAL", manual=(1.1, 0.9), diverging=True) == (0.9, 1.1)


def test_noise_floor_widens_only_narrow_percentile_ranges():
    noise = np.random.default_rng(0).normal(0, 1e-13, 1000)
    assert color_range(noise, diverging=True, min_span=1e-8) == (-1e-8, 1e-8)
    lo, hi = color_range(np.abs(noise), min_span=1e-8)
    assert hi - lo == pytest.approx(1e-8)
    wide = np.linspace(0, 1, 100)
    assert color_range(wide, min_span=1e-8) == color_range(wide)
    assert color_range(noise, mode="MANUAL", manual=(-1e-12, 1e-12), min_span=1.0) == (-1e-12, 1e-12)


def test_map_colors_ends_clamp_and_grey():
    values = np.array([-5.0, 0.0, 0.5, 1.0, 7.0, 0.3])
    defined = np.array([True, True, True, True, True, False])
    rgba = map_colors(values, defined, 0.0, 1.0, "viridis")
    assert rgba.dtype == np.float32 and rgba.shape == (6, 4) and (rgba[:, 3] == 1).all()
    np.testing.assert_allclose(rgba[0, :3], srgb_to_linear(COLORMAPS["viridis"][0]), rtol=1e-6)
    np.testing.assert_array_equal(rgba[0], rgba[1])  # clamped below
    np.testing.assert_array_equal(rgba[3], rgba[4])  # clamped above
    np.testing.assert_allclose(rgba[5, :3], srgb_to_linear(UNDEFINED_SRGB), rtol=1e-6)
    middle = map_colors(np.zeros(1), None, -1.0, 1.0, "coolwarm")[0, :3]
    np.testing.assert_allclose(middle, srgb_to_linear(COLORMAPS["coolwarm"][4]), rtol=1e-6)
    flat = map_colors(np.ones(3), None, 2.0, 2.0)  # empty range: the middle, not NaN
    assert np.isfinite(flat).all()


def test_sparkline_is_a_histogram_of_the_clamped_values():
    values = np.concatenate((np.zeros(100), np.ones(10), [50.0]))
    line = sparkline(values, None, 0.0, 1.0, bins=4)
    assert line == "█▁▁▂"  # 100 in the first bin, 11 (10 + the clamped outlier) in the last
    assert sparkline(values, np.zeros(len(values), bool), 0.0, 1.0) == ""


@pytest.mark.parametrize("colormap", sorted(COLORMAPS))
def test_lookup_table_matches_exact_srgb_interpolation(colormap):
    points = COLORMAPS[colormap]
    t = np.linspace(0.0, 1.0, 100_001)
    x = t * (len(points) - 1)
    i = np.minimum(x.astype(np.int64), len(points) - 2)
    f = (x - i)[:, None]
    exact = srgb_to_linear(points[i] * (1.0 - f) + points[i + 1] * f)
    rgba = map_colors(t, None, 0.0, 1.0, colormap)
    assert np.abs(rgba[:, :3] - exact).max() < 1e-6
    np.testing.assert_array_equal(rgba[:, 3], 1.0)


def test_map_colors_nan_gets_the_middle_and_infinities_the_ends():
    rgba = map_colors(np.array([np.nan, np.inf, -np.inf, 0.5, 1.0, 0.0]), None, 0.0, 1.0, "coolwarm")
    np.testing.assert_array_equal(rgba[0], rgba[3])  # NaN: the middle color
    np.testing.assert_array_equal(rgba[1], rgba[4])  # +inf clamps to the top
    np.testing.assert_array_equal(rgba[2], rgba[5])  # -inf to the bottom
    np.testing.assert_allclose(rgba[4, :3], srgb_to_linear(COLORMAPS["coolwarm"][-1]), rtol=1e-6)
    assert np.isfinite(rgba).all() and (rgba[:, 3] == 1).all()


def _histogram_line(values, defined, lo, hi, bins=24):
    """The reference: np.histogram of the defined values clamped to [lo, hi], as block characters."""
    if not hi > lo:
        return ""
    picked = np.asarray(values)[np.asarray(defined, dtype=bool)]
    counts, _ = np.histogram(np.clip(picked, lo, hi), bins=bins, range=(lo, hi))
    if not counts.sum():
        return ""
    levels = np.ceil(counts / counts.max() * (len(SPARK_BLOCKS) - 1)).astype(int)
    return "".join(SPARK_BLOCKS[k] for k in levels)


@pytest.mark.parametrize("seed", range(4))
def test_presorted_values_give_the_same_range_and_histogram(seed):
    rng = np.random.default_rng(seed)
    values = np.round(rng.normal(0.0, 1.0, 5001), 1)  # many ties, some exactly on bin edges
    values[:3] = (np.inf, -np.inf, np.nan)  # clamped to the ends; NaN counted nowhere
    defined = rng.random(len(values)) > 0.1
    defined[:3] = True
    presorted = sorted_defined(values, defined)
    np.testing.assert_array_equal(presorted, np.sort(values[defined]))  # NaN last
    finite = values[3:], defined[3:]  # (a NaN makes either percentile NaN)
    for percentile in (0.0, 5.0, 25.0):
        for diverging in (False, True):
            assert color_range(*finite, percentile=percentile, diverging=diverging,
                               presorted=sorted_defined(*finite)) \
                == color_range(*finite, percentile=percentile, diverging=diverging)
    edges = (-1.2, 1.2)  # 24 bins of 0.1: the rounded values fall on their edges
    for lo, hi in (edges, (-5.0, 5.0), (0.3, 0.30001), (1.0, 1.0)):
        assert sparkline(values, defined, lo, hi, presorted=presorted) == _histogram_line(values, defined, lo, hi)
        assert sparkline(values, defined, lo, hi) == _histogram_line(values, defined, lo, hi)
    assert sparkline(values, np.zeros(len(values), bool), -1, 1, presorted=sorted_defined(values, [False] * len(values))) == ""


def test_sorted_percentiles_equal_numpys_to_the_last_bit():
    from addon.core.colormap import sorted_percentiles

    rng = np.random.default_rng(3)
    for _ in range(500):
        n = int(rng.integers(1, 3000))
        a = np.sort(rng.standard_normal(n) * 10.0 ** rng.uniform(-8, 8))
        percents = [0.0, 5.0, 95.0, 100.0, 49.9, 50.1, float(rng.uniform(0, 100))]
        assert sorted_percentiles(a, percents) == np.percentile(a, percents).tolist()
    ties = np.sort(rng.integers(0, 3, 101).astype(float))  # equal neighbors, integers
    assert sorted_percentiles(ties, [5.0, 95.0]) == np.percentile(ties, [5.0, 95.0]).tolist()



@pytest.mark.parametrize("presorted", [False, True])
def test_non_finite_values_are_left_out_of_the_range(presorted):
    # One NaN made the range (nan, nan); an inf made it reach infinity.
    values = np.r_[np.arange(101.0), np.nan, np.inf, -np.inf]
    ordered = sorted_defined(values) if presorted else None
    assert color_range(values, presorted=ordered) == (5.0, 95.0)
    assert color_range(values, percentile=0.0, presorted=ordered) == (0.0, 100.0)
    nothing = np.array([np.nan, np.inf])
    assert color_range(nothing, presorted=sorted_defined(nothing) if presorted else None) == (0.0, 1.0)


def test_bad_range_and_map_arguments_are_refused_clearly():
    values = np.linspace(0.0, 1.0, 11)
    with pytest.raises(ValueError, match=r"^percentile must be a number from 0 to 50, not nan$"):
        color_range(values, percentile=np.nan)  # (numpy's own message came out)
    with pytest.raises(ValueError, match=r"^a manual color range must be two finite numbers, not \(nan, 1.0\)$"):
        color_range(values, mode="MANUAL", manual=(np.nan, 1.0))
    with pytest.raises(ValueError, match=r"^colormap must be one of \('viridis', 'coolwarm'\), not 'jet'$"):
        map_colors(values, None, 0.0, 1.0, "jet")  # (a bare KeyError)
    with pytest.raises(ValueError, match=r"^values must be a 1-D array, one value per vertex, not of shape \(\)$"):
        map_colors(0.5, None, 0.0, 1.0)  # (a bare TypeError)
    with pytest.raises(ValueError, match=r"^defined has shape \(3,\) for 11 values$"):
        map_colors(values, np.ones(3, bool), 0.0, 1.0)
    assert map_colors(values, None, 0.0, 1.0).shape == (11, 4)
