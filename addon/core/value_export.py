"""Write per-vertex values to CSV or NPY files, atomically (a failed write leaves no partial file)."""

from __future__ import annotations

import os
import tempfile

import numpy as np

__all__ = ["write_values_csv", "write_values_npy"]


def _umask():
    """The process's umask: read from /proc where there is one (setting it to read it back, the
    fallback, would for an instant give files that other threads create the wrong mode)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _atomic(path, write):
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        # mkstemp makes the file private (0600); the result gets what a plain open() would give.
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def write_values_csv(path, positions, columns):
    """CSV with a header ``vertex,x,y,z,<names...>``; one row per vertex.

    ``positions: (n,3)``; ``columns: {name: (n,) values}`` in the order to write.
    """
    positions = np.asarray(positions, dtype=np.float64)
    names = list(columns)
    table = np.column_stack([np.arange(len(positions)), positions] + [np.asarray(columns[k]) for k in names])
    header = ",".join(["vertex", "x", "y", "z"] + names)
    fmt = ["%d"] + ["%.9g"] * (table.shape[1] - 1)

    def write(f):
        np.savetxt(f, table, delimiter=",", header=header, comments="", fmt=fmt)

    _atomic(path, write)
    return [path]


def write_values_npy(base, positions, columns):
    """``<base>.positions.npy`` (n,3) and ``<base>.<name>.npy`` (n,) float32 per column. Returns the paths."""
    written = []
    arrays = {"positions": np.asarray(positions, dtype=np.float32)}
    arrays.update({k: np.asarray(v, dtype=np.float32) for k, v in columns.items()})
    for name, array in arrays.items():
        path = f"{base}.{name}.npy"
        _atomic(path, lambda f, a=array: np.save(f, a))
        written.append(path)
    return written
