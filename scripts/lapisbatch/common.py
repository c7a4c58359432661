"""What every part of the batch tool shares: exit codes, file formats, the names of the value
attributes the operators write, BatchError, the failure that becomes one line on stderr, and the
names of the temporary files a file is written under before it is renamed into place (the staged
outputs, the --report), which say whose they are, so that a later run can remove a killed one's."""

import hashlib
import os
import re
import socket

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


def _process_tag():
    """8 hex digits naming the host and the pid namespace this process runs in: a pid means a
    process only there (a container, another machine writing to the same NFS folder have their
    own). Without /proc (not Linux), the host alone."""
    try:
        namespace = os.readlink("/proc/self/ns/pid")
    except OSError:
        namespace = ""
    return hashlib.sha1(f"{socket.gethostname()}|{namespace}".encode()).hexdigest()[:8]


#: See :func:`_process_tag`.
PROCESS_TAG = _process_tag()


def _temporary_mark(pid, kind="tmp"):
    """What a temporary file's name holds after its stem: ``lapis-tmp-<tag>-<pid>`` (``kind``
    "kept": ``lapis-kept-<tag>-<pid>``, a file a commit keeps aside, see :data:`_KEPT`)."""
    return f"lapis-{kind}-{PROCESS_TAG}-{pid}"


def _longest_name(folder):
    """The longest file name ``folder`` takes, in bytes."""
    try:
        return os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError, AttributeError):
        return 255


def _temporary_name(folder, name, k, kind="tmp"):
    """``.<stem>.lapis-tmp-<tag>-<pid>-<k><ext>`` for the file ``name`` (an output, the report;
    ``kind`` "kept": ``lapis-kept-``, the earlier file of an output a commit keeps aside); its
    stem cut short when that would be longer than the folder's longest name (255 bytes: 30 more
    than ``name``, so a valid name of 226 bytes or more failed, blaming the final file)."""
    stem, ext = os.path.splitext(name)
    tail = f".{_temporary_mark(os.getpid(), kind)}-{k}{ext}"
    longest = _longest_name(folder)
    room = longest - 1 - len(os.fsencode(tail))
    if len(os.fsencode(stem)) > room:  # (no half UTF-8 character; the pid and k keep it unique)
        stem = os.fsencode(stem)[:max(room, 0)].decode("utf-8", "ignore") or "x"
    return f".{stem}{tail}"


#: The name of a temporary file (:func:`_temporary_name`), ``.<stem>.lapis-tmp-<tag>-<pid>-<k><ext>``:
#: what :func:`outputs.remove_dead_temporaries` looks for.
_TEMPORARY = re.compile(r"\..+\.lapis-tmp-(?P<tag>[0-9a-f]{8})-(?P<pid>[0-9]+)-[0-9]+(\.[^.]+)?")

#: The name of an output's earlier file that a commit keeps aside until its last rename is done
#: (:func:`outputs._keep_aside`), ``.<stem>.lapis-kept-<tag>-<pid>-<k><ext>``: a name apart from
#: :data:`_TEMPORARY`, so that no clean-up removes it with the temporary files. A commit that
#: could not finish (killed, or a rename it could not take back) leaves it as the only copy of
#: what the user had: :func:`outputs.kept_aside_left` finds it and says how to put it back.
_KEPT = re.compile(r"\.(?P<stem>.+)\.lapis-kept-(?P<tag>[0-9a-f]{8})-(?P<pid>[0-9]+)-[0-9]+(?P<ext>\.[^.]+)?")
