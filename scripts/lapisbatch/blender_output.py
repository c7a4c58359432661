"""Blender's own output around each call (importers, operators, exporters): caught from the
file descriptors, then sorted into warnings on stderr and progress on stdout; and an
operator's error turned into one line."""

import contextlib
import os
import re
import sys
import threading

from . import report, signals
from .report import _echo, _warn


def _blender_message(error):
    """``RuntimeError("Error: why\\n")`` from an operator -> ``"why"``.

    An exception inside an operator's Python code reaches the script as a RuntimeError whose
    text is the whole traceback: its last line says what happened. A Ctrl-C or SIGTERM that
    arrived meanwhile (Python raised KeyboardInterrupt in the operator) is raised again here.
    """
    text = str(error).strip()
    for prefix in ("Error: ", "Warning: "):
        if text.startswith(prefix):
            text = text[len(prefix):]
    lines = [line.strip() for line in text.split("\n") if line.strip()]
    if lines and lines[-1].startswith("Location: "):  # where the operator was called from
        lines.pop()
    if lines and "Traceback (most recent call last)" in lines[0]:
        if lines[-1].startswith("KeyboardInterrupt") or signals._signalled is not None:
            raise KeyboardInterrupt
        return lines[-1]
    return " ".join(lines[0].split()) if lines else type(error).__name__


#: The add-on's background progress lines (``operators.common.Progress``): passed on at once.
_PROGRESS_LINE = re.compile(r"^Lapis .*: [\d,]+ of [\d,]+ done, [\d.]+ s$")


@contextlib.contextmanager
def _blender_output(where=None):
    """Collect what Blender's C code and the operators print meanwhile (both to stdout and to
    stderr: the importers log their errors there), then sort it: its ``Warning:`` lines (Lapis'
    reports of degraded results: modifiers left out, bow-tie vertices, flipped triangles, a solver
    that stopped early) and the WARNING lines of Blender's log (an importer that dropped faces:
    :data:`_LOG_LINE`) are warnings on stderr, named after ``where`` (the input), also with
    ``--quiet``; an ``Error:`` report (or log ERROR) of a call that still succeeded too; the rest
    is progress on stdout, dropped with ``--quiet`` (:data:`report._quiet`). An ``Error:`` line of a call
    that failed, and anything printed while a signal stops the run (the KeyboardInterrupt
    traceback of the operator it hit), are left out, on stdout too: the one-line message of the
    script says what happened.
    The add-on's own progress lines of a long call (:data:`_PROGRESS_LINE`) are passed on as
    they come, through a pipe read by a thread: held back to the call's end, they would say
    nothing about a step that runs for minutes."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    read_end, write_end = os.pipe()
    collected = []

    def relay():
        with os.fdopen(read_end, "rb") as pipe:
            for raw in pipe:
                line = raw.decode("utf-8", "replace").rstrip("\r\n")
                if _PROGRESS_LINE.match(line):
                    if not report._quiet and signals._signalled is None:
                        os.write(saved[0], (report._line_prefix + line + "\n").encode("utf-8"))
                else:
                    collected.append(line)

    reader = threading.Thread(target=relay, name="lapis_batch_output", daemon=True)
    reader.start()
    failed = False
    try:
        os.dup2(write_end, 1)
        os.dup2(write_end, 2)
        os.close(write_end)  # (fds 1 and 2 hold the pipe now; restoring them ends the reader)
        try:
            yield
        except BaseException:
            failed = True
            raise
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        reader.join()
        for fd in saved:
            os.close(fd)
        text = "\n".join(collected)
        if signals._signalled is None and not (failed and "KeyboardInterrupt" in text):
            _pass_on(text, where, failed)


#: A warning or error of Blender's own log ("00:00.492  io.obj  | WARNING Invalid vertex index
#: 99999 (valid range [0, 4)), ignoring face"): the importers say so when they drop faces.
_LOG_LINE = re.compile(r"^[\d:.]+\s+(?P<logger>\S+)\s+\|\s+(?P<level>WARNING|ERROR|FATAL)\s+(?P<message>.*\S)\s*$")
#: The log's format before Blender 5.0 ("WARN (io.obj): source/.../obj_import_file_reader.cc:258
#: geom_add_polygon: Invalid vertex index 275 (valid range [0, 266)), ignoring face", 4.5).
_OLD_LOG_LINE = re.compile(r"^(?P<level>WARN|ERROR|FATAL) \((?P<logger>[^)\s]+)\): \S+:\d+ [^:\s]+: (?P<message>.*\S)\s*$")
#: The same warning of Blender 4.2's OBJ importer, which printed it without the log's prefix.
_DROPPED_FACE = re.compile(r"^Invalid (vertex|UV|normal|texture coordinate) index .*, ignoring face$", re.IGNORECASE)


#: Warnings of one kind (:func:`_warning_kind`) passed on per Blender call; the rest are counted.
MAX_ALIKE_WARNINGS = 20
#: Control characters (ESC, NUL, ...; not tab) in Blender's output: a binary file read as text
#: puts them in its messages, and a terminal would act on them.
_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f]")


def _warning_kind(message):
    """``"io.obj: OBJ element not recognized"`` of ``"io.obj: OBJ element not recognized: 'x'"``,
    ``"io.ply: # faces dropped"`` of ``"io.ply: 12 faces dropped: 'x'"``: the message up to what
    it quotes, its numbers masked (:func:`_warning_shape`): cut at the first digit instead, all
    the warnings that start with a number would be one kind, and share one cap."""
    logger, _, rest = _warning_shape(message).partition(": ")
    return f"{logger}: {_KIND_END.split(rest, maxsplit=1)[0].strip()}"


def _warning_shape(message):
    """``message`` with each number masked as "#": warnings that differ only in their numbers
    have one shape."""
    return _NUMBER.sub("#", message)


#: Where a warning's kind ends (:func:`_warning_kind`): a colon or a quote.
_KIND_END = re.compile(r"""[:'"]""")
_NUMBER = re.compile(r"\d+")


def _pass_on(text, where, failed):
    """Blender's output, sorted as :func:`_blender_output` says. Log lines that differ only in
    their numbers (one per dropped face: thousands) are one warning with their count; the
    others like it stay in the progress. Of the log's warnings of one kind that differ in more
    (a binary file named .obj: one per "line" of it, 11,000), the first
    :data:`MAX_ALIKE_WARNINGS` are passed on and the rest counted in one more. Control
    characters are shown as "?"."""
    named = f"{where}: " if where else ""
    warnings, alike, kinds = [], {}, {}
    text = _CONTROL.sub("?", text)
    for line in text.splitlines():
        log = _LOG_LINE.match(line) or _OLD_LOG_LINE.match(line)
        if log is None and _DROPPED_FACE.match(line.strip()):
            message = f"io.obj: {line.strip()}"
        elif log is not None and not (failed and not log["level"].startswith("WARN")):
            message = f"{log['logger']}: {log['message']}"
        else:
            message = None
        if message is not None:
            shape = _warning_shape(message)
            kind = _warning_kind(message)
            if shape in alike:
                alike[shape][1] += 1
                if not report._quiet:
                    _echo(line)
            elif kinds.get(kind, 0) >= MAX_ALIKE_WARNINGS:
                kinds[kind] += 1
            else:
                kinds[kind] = kinds.get(kind, 0) + 1
                alike[shape] = [message, 0]
                warnings.append(alike[shape])
        elif line.startswith("Warning: "):
            warnings.append([line[len("Warning: "):].strip(), 0])
        elif line.startswith("Error: "):
            if not failed:  # (a failed call's error is the script's own one-line message)
                warnings.append([line[len("Error: "):].strip(), 0])
        elif not report._quiet and line.strip():
            _echo(line)
    for message, more in warnings:
        _warn(named + message + (f" (and {more:,} more like it)" if more else ""))
    for kind, n in kinds.items():
        if n > MAX_ALIKE_WARNINGS:
            _warn(f"{named}{kind}: {n - MAX_ALIKE_WARNINGS:,} more warnings of this kind left out")
