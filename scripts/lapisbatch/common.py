"""What every part of the batch tool shares: exit codes, file formats, the names of the value
attributes the operators write, and BatchError, the failure that becomes one line on stderr."""

EXIT_OK = 0
EXIT_FAILED = 1  # an input could not be read or processed, or an output could not be written
EXIT_USAGE = 2   # the command line is wrong: unknown option, step, parameter or value

INPUT_FORMATS = (".obj", ".ply", ".stl", ".blend")
OUTPUT_FORMATS = ("ply", "obj", "blend")
VALUE_FORMATS = ("npy", "csv")
#: FLOAT POINT attributes written by mesh.lapis_curvature, by kind (SPEC §3).
CURVATURE_ATTRIBUTES = {
    "UNIFORM_MEAN": "mean_curvature_uniform",
    "MEAN": "mean_curvature",
    "GAUSSIAN": "gaussian_curvature",
}
#: FLOAT POINT attributes written by mesh.lapis_principal_curvatures (all four, every time).
PRINCIPAL_ATTRIBUTES = ("principal_curvature_max", "principal_curvature_min", "shape_index", "curvedness")
#: Every per-vertex value the batch exports (PLY properties, .npy files, CSV columns), in CSV order.
VALUE_ATTRIBUTES = tuple(CURVATURE_ATTRIBUTES.values()) + PRINCIPAL_ATTRIBUTES


class BatchError(Exception):
    """A failure reported as one line on stderr; ``code`` is the exit code."""

    def __init__(self, message, code=EXIT_FAILED):
        super().__init__(message)
        self.code = code


def _plural(n, word):
    """ "1 file", "2 files", "1,000 files"."""
    return f"{n:,} {word}{'' if n == 1 else 's'}"
