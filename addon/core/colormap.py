"""Per-vertex values to colors, the way the exercise's viewer shows them.

The reference range is robust: the 5th to 95th percentile of the defined
values (values outside are clamped), so a few outliers do not wash the map
out. Unsigned quantities use a sequential map (viridis); signed ones a
diverging map (cool–warm) centered on zero. Vertices without a defined value
are neutral gray. Colors are returned scene-linear, as Blender's
FLOAT_COLOR attributes store them.
"""

from __future__ import annotations

import numpy as np

__all__ = ["COLORMAPS", "UNDEFINED_SRGB", "color_range", "map_colors", "sorted_defined", "srgb_to_linear",
           "sparkline"]

# Control points in sRGB, evenly spaced on [0, 1].
COLORMAPS = {
    "viridis": np.array([
        (0.267004, 0.004874, 0.329415), (0.282623, 0.140926, 0.457517),
        (0.253935, 0.265254, 0.529983), (0.206756, 0.371758, 0.553117),
        (0.163625, 0.471133, 0.558148), (0.127568, 0.566949, 0.550556),
        (0.134692, 0.658636, 0.517649), (0.266941, 0.748751, 0.440573),
        (0.477504, 0.821444, 0.318195), (0.741388, 0.873449, 0.149561),
        (0.993248, 0.906157, 0.143936),
    ]),
    "coolwarm": np.array([
        (0.230, 0.299, 0.754), (0.406, 0.537, 0.934), (0.602, 0.731, 0.999),
        (0.788, 0.845, 0.939), (0.865, 0.865, 0.865), (0.958, 0.798, 0.704),
        (0.969, 0.608, 0.472), (0.887, 0.392, 0.300), (0.706, 0.016, 0.150),
    ]),
}

#: Color of vertices without a value (boundary, degenerate), sRGB.
UNDEFINED_SRGB = (0.35, 0.35, 0.35)


def srgb_to_linear(c):
    """sRGB transfer function inverse, elementwise on an array in [0, 1]."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def sorted_defined(values, defined=None):
    """(k,) float64: the values where ``defined`` (all if None), sorted.

    :func:`color_range` and :func:`sparkline` both accept it (``presorted=``): one sort
    (10 ms at 1M values) serves the percentile range and the histogram, which otherwise
    select and partition, and bin, the values each (37 ms together).
    """
    values = np.asarray(values, dtype=np.float64)
    if defined is not None:
        defined = np.asarray(defined, dtype=bool)
    picked = values if defined is None or defined.all() else values[defined]
    return np.sort(picked)


def sorted_percentiles(ascending, percents):
    """``np.percentile(ascending, percents)`` (its default ``'linear'`` method, to the last bit)
    of an ascending ``(k,)`` array, ``k > 0``, as a list of floats: read at the two entries around
    each virtual index, where ``np.percentile`` would first partition the whole array again
    (6 ms at 1M values)."""
    n = len(ascending)
    result = []
    for virtual in ((n - 1) * np.true_divide(np.asarray(percents, dtype=np.float64), 100)).tolist():
        # numpy's own steps: the last entry from n - 1 on (index -1, so gamma = virtual + 1), the
        # first below 0, then a + (b - a) γ, or b - (b - a)(1 - γ) from γ = ½.
        below = -1 if virtual >= n - 1 else (0 if virtual < 0 else int(np.floor(virtual)))
        above = -1 if virtual >= n - 1 else (0 if virtual < 0 else below + 1)
        gamma = virtual - below
        a, b = ascending[below], ascending[above]
        step = b - a
        result.append(float(b - step * (1 - gamma) if gamma >= 0.5 else a + step * gamma))
    return result


def color_range(values, defined=None, mode="PERCENTILE", percentile=5.0, manual=(0.0, 1.0),
                diverging=False, min_span=0.0, presorted=None):
    """The value range ``(lo, hi)`` a color map spans.

    ``mode='PERCENTILE'``: the ``percentile``-th to ``(100 - percentile)``-th
    percentile of the defined values (5 → the exercise's 5 %–95 % clamp; 0 →
    full range). ``mode='MANUAL'``: ``manual``, as given (swapped if reversed), for every map.
    ``diverging=True`` makes a percentile range symmetric about zero so zero maps to the map's
    neutral middle (a manual range is the user's: ``(0.9, 1.1)`` on a Gaussian map stays that).
    ``min_span``: a percentile range narrower than this (``hi - lo``, or the
    half-width when diverging) is widened to it, so rounding noise on a flat
    region is not stretched over the whole color map. ``presorted``: :func:`sorted_defined`
    of ``values, defined``, if the caller has it (the same range, faster).

    NaN and infinite values are left out of a percentile range (they gave ``(nan, nan)``); a
    ``percentile`` or ``manual`` bound that is not a finite number is refused (``ValueError``).
    """
    if mode == "MANUAL":
        lo, hi = float(manual[0]), float(manual[1])
        if not (np.isfinite(lo) and np.isfinite(hi)):
            raise ValueError(f"a manual color range must be two finite numbers, not ({lo}, {hi})")
    elif mode == "PERCENTILE":
        p = float(percentile)
        if not np.isfinite(p):
            raise ValueError(f"percentile must be a number from 0 to 50, not {p}")
        if presorted is not None:
            picked = presorted
            if len(picked) and not (np.isfinite(picked[0]) and np.isfinite(picked[-1])):  # (sorted: NaN last)
                picked = picked[np.searchsorted(picked, -np.inf, side="right"):
                                np.searchsorted(picked, np.inf, side="left")]
        else:
            values = np.asarray(values, dtype=np.float64)
            picked = values if defined is None else values[np.asarray(defined, dtype=bool)]
            finite = np.isfinite(picked)
            if not finite.all():
                picked = picked[finite]
        if len(picked) == 0:
            return (-1.0, 1.0) if diverging else (0.0, 1.0)
        p = min(max(p, 0.0), 49.9)
        if presorted is not None:
            lo, hi = sorted_percentiles(picked, [p, 100.0 - p])
        else:
            lo, hi = (float(x) for x in np.percentile(picked, [p, 100.0 - p]))
    else:
        raise ValueError(f"mode must be 'PERCENTILE' or 'MANUAL', not {mode!r}")
    if lo > hi:
        lo, hi = hi, lo
    if mode == "MANUAL":
        return lo, hi
    if diverging:
        m = max(abs(lo), abs(hi), min_span)
        lo, hi = -m, m
    elif hi - lo < min_span:
        hi = lo + min_span
    return lo, hi


#: Lookup-table entries per color-map segment: linear interpolation between them is within
#: 1e-6 of the exact sRGB-interpolated color, and skips a power function per channel.
_LUT_STEPS = 256
_luts = {}


def _linear_lut(colormap):
    """``(colors (L,4), steps (L,4))`` float32: scene-linear RGBA of ``colormap`` sampled finely
    (the control points exactly; alpha 1), and each entry's difference to the next (alpha 0,
    and 0 after the last entry)."""
    lut = _luts.get(colormap)
    if lut is None:
        points = COLORMAPS[colormap]
        segments = len(points) - 1
        x = np.linspace(0.0, segments, segments * _LUT_STEPS + 1)
        i = np.minimum(x.astype(np.int64), segments - 1)
        f = (x - i)[:, None]
        linear = srgb_to_linear(points[i] * (1.0 - f) + points[i + 1] * f)
        colours = np.ones((len(x), 4), dtype=np.float32)
        colours[:, :3] = linear
        steps = np.zeros((len(x), 4), dtype=np.float32)
        steps[:-1, :3] = np.diff(linear, axis=0)
        lut = _luts[colormap] = (colours, steps)
    return lut


def map_colors(values, defined, lo, hi, colormap="viridis"):
    """RGBA ``(n,4) float32`` scene-linear colors of ``values`` clamped to ``[lo, hi]``.

    The map is interpolated in sRGB between its control points, then converted to linear.
    A NaN value, or an empty ``[lo, hi]``, gets the map's middle color. ``values: (n,)``,
    ``defined: (n,) bool`` or None, ``colormap`` one of :data:`COLORMAPS` (``ValueError``
    otherwise).
    """
    if colormap not in COLORMAPS:
        raise ValueError(f"colormap must be one of {tuple(COLORMAPS)}, not {colormap!r}")
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 1:
        raise ValueError(f"values must be a 1-D array, one value per vertex, not of shape {values.shape}")
    if defined is not None and np.shape(defined) != values.shape:
        raise ValueError(f"defined has shape {np.shape(defined)} for {len(values):,} values")
    colours, steps = _linear_lut(colormap)
    top = len(colours) - 1
    span = hi - lo
    if span > 0 and np.isfinite(span):
        x = np.subtract(values, lo)
        x *= top / span
        np.clip(x, 0.0, top, out=x)
        nan = np.isnan(x)  # (what clip left: one test, where nan_to_num makes three passes)
        if nan.any():
            x[nan] = 0.5 * top
    else:
        x = np.full(len(values), 0.5 * top)
    i = x.astype(np.intp)
    x -= i  # the fraction between entries i and i + 1 (0 at the top entry, whose step is 0)
    fraction = x.astype(np.float32)[:, None]
    # Whole RGBA rows of the table: two row gathers instead of six per-channel ones.
    rgba = np.take(colours, i, axis=0, mode="clip")
    rise = np.take(steps, i, axis=0, mode="clip")
    rise *= fraction
    rgba += rise
    if defined is not None:
        undefined = ~np.asarray(defined, dtype=bool)
        if undefined.any():
            rgba[undefined] = (*srgb_to_linear(UNDEFINED_SRGB), 1.0)
    return rgba


SPARK_BLOCKS = "▁▂▃▄▅▆▇█"


def sparkline(values, defined, lo, hi, bins=24, presorted=None):
    """A histogram of the defined values on ``[lo, hi]`` (clamped) as a string of block characters.

    Short enough for a panel label; empty when there is nothing to show. ``presorted``:
    :func:`sorted_defined` of ``values, defined``, if the caller has it (else it is made here).
    """
    if not hi > lo:
        return ""
    if presorted is None:
        presorted = sorted_defined(values, defined)
    # The bins of np.histogram(clip(values, lo, hi), bins, range=(lo, hi)): bin k holds
    # edges[k] <= v < edges[k+1] (the last bin also hi, and the clamped values beyond either
    # end), counted from the sorted values' positions of the inner edges. NaN (sorted last)
    # counts nowhere, as in np.histogram.
    edges = np.linspace(lo, hi, bins + 1)
    total = int(np.searchsorted(presorted, np.inf, side="right"))
    if total == 0:
        return ""
    below = np.searchsorted(presorted, edges[1:-1], side="left")
    counts = np.diff(np.concatenate(([0], below, [total])))
    top = counts.max()
    levels = np.ceil(counts / top * (len(SPARK_BLOCKS) - 1)).astype(int) if top else counts
    return "".join(SPARK_BLOCKS[k] for k in levels)
