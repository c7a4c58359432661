"""What a run tells: progress lines on stdout, warning and error lines on stderr, the --report
JSON file, and the summary table of a run whose inputs are each on their own."""

import json
import os
import sys

from .common import EXIT_USAGE, BatchError, _temporary_name

#: ``--quiet``: Blender's own output is dropped too (see :func:`blender_output._blender_output`).
_quiet = False


def _warn(message):
    """A result that is written but degraded, or not all the user asked for: one line on stderr
    (also with --quiet: a pipeline must be able to see it). A --jobs worker's stderr is its
    crash log, so there they go into the input's record (:data:`_warnings`), for the parent."""
    line = f"lapis_batch: warning: {message}"
    if _warnings is not None:
        _warnings.append(line)
    else:
        _stderr_line(line)


def _stderr_line(line):
    """A warning or error line on stderr, kept for --report too."""
    if _report is not None:
        _report["warnings" if line.startswith("lapis_batch: warning: ") else "errors"].append(line)
    _write_line(sys.stderr, line)


def _write_line(stream, line):
    """``line`` and its newline in one write: ``print`` writes them apart, and with
    PYTHONUNBUFFERED (write-through streams) that is two writes, between which another --jobs
    worker's line could land (two lines run together, the newlines after both)."""
    stream.write(line + "\n")
    stream.flush()


#: --report: what the run did, filled as it goes (see :func:`write_report`), else None.
_report = None
#: The inputs being processed now (a --jobs run: those sent to a worker that has not answered yet).
_in_progress = set()


def _report_path(argv):
    """The ``--report`` argument, read ahead of the parse, so that a usage error the parse finds
    is reported in it too (a pipeline must not read an earlier run's report as this one's)."""
    for k, arg in enumerate(argv):
        if arg == "--":
            break
        if arg == "--report" and k + 1 < len(argv):
            return argv[k + 1]
        if arg.startswith("--report="):
            return arg[len("--report="):]
    return None


def _check_report_path(path):
    """``BatchError`` (usage) unless ``path`` is a .json file that can be written: any other name
    could be an input or an output (a mesh, a .npy or .csv), which the report would replace."""
    if os.path.splitext(path)[1].lower() != ".json":
        raise BatchError(f"--report {path}: the report must be a .json file", EXIT_USAGE)
    if os.path.isdir(path):
        raise BatchError(f"--report {path}: is a folder", EXIT_USAGE)
    folder = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as error:
        raise BatchError(f"--report {path}: cannot make its folder: {error.strerror or error}", EXIT_USAGE) from None
    if not os.access(folder, os.W_OK):
        raise BatchError(f"--report {path}: its folder cannot be written", EXIT_USAGE)


def write_report(path, code, status="finished"):
    """Write --report's JSON (atomically: a reader never sees half of it). ``status`` "running",
    ``code`` None: the stub written as the run starts, which a killed run (SIGKILL, the OOM killer)
    leaves in place of an earlier run's report. Every input of the plan is listed: those the run
    did not get to are "not run", those it was on when a signal stopped it "interrupted"."""
    report = dict(_report, status=status, exit_code=code)
    planned, records = report.pop("planned", []), list(report["inputs"])
    records += [None] * (len(planned) - len(records))
    for k, record in enumerate(records):
        if record is None and k < len(planned):
            records[k] = {"input": planned[k], "status": "interrupted" if planned[k] in _in_progress else "not run",
                          "vertices": None, "seconds": 0.0, "outputs": []}
    # (a --jobs worker's warnings came with its record: they are in the run's list already)
    report["inputs"] = [{k: v for k, v in r.items() if k != "warnings"} for r in records if r]
    if not report.pop("committed", True):  # all or nothing, and not all: none of it was written
        report["inputs"] = [dict(r, status="withheld", outputs=[]) if r["status"] == "ok" else r
                            for r in report["inputs"]]
    report["written"] = sorted({os.path.abspath(f) for r in report["inputs"] if r.get("status") == "ok"
                                for f in r.get("outputs", ())})
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    # (tagged as the staged outputs are: a run killed meanwhile leaves it to the next run's sweep)
    tmp = os.path.join(folder, _temporary_name(folder, os.path.basename(path), 0))
    try:
        with open(tmp, "w", encoding="utf-8") as handle:
            json.dump(report, handle, indent=1, default=str)
            handle.write("\n")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


#: In a --jobs worker: the warnings of the input it is on (see :func:`_warn`), else None.
_warnings = None


def _echo(line):
    """A progress line on stdout (see :func:`_logger`), named after its input in a --jobs worker,
    whose lines interleave with the other workers' (:data:`_line_prefix`)."""
    if _line_prefix and line.startswith("lapis: " + _line_prefix):  # (name the input once)
        line = line[len("lapis: " + _line_prefix):]
    _write_line(sys.stdout, _line_prefix + line)


#: In a --jobs worker: "INPUT: " for the input it is on, put before each of its progress lines.
_line_prefix = ""


def _logger(plan):
    global _quiet
    _quiet = plan.quiet
    return (lambda line: None) if plan.quiet else _echo


def _report_done(log, i, records, total):
    record = records[i]
    what = "" if record["status"] == "ok" else f": {_short_error(record)}"
    log(f"lapis: ({sum(r is not None for r in records)}/{total}) {record['input']}: {record['status']} "
        f"in {record['seconds']:.2f} s{what}")


def _short_error(record):
    """The error without the input's name in front (the table has a column for it)."""
    error = record["error"] or ""
    prefix = f"{record['input']}: "
    return error[len(prefix):] if error.startswith(prefix) else error


def summary_table(records, out_dir):
    """input | status | vertices | time | outputs (relative to --out) or the one-line error."""
    rows = []
    for r in records:
        if r["status"] == "ok":
            detail = ", ".join(os.path.relpath(p, out_dir) for p in r["outputs"]) or "(no files)"
        else:
            detail = _short_error(r)
        vertices = f"{r['vertices']:,}" if r.get("vertices") is not None else "-"
        rows.append((r["input"], r["status"], vertices, f"{r.get('seconds', 0.0):.2f} s", detail))
    head = ("input", "status", "vertices", "time", "outputs / error")
    widths = [max(len(row[k]) for row in rows + [head]) for k in range(4)]
    lines = [f"lapis: summary of {len(records)} input{'s' if len(records) != 1 else ''}"]
    for row in [head] + rows:
        lines.append("  " + "  ".join([row[0].ljust(widths[0]), row[1].ljust(widths[1]),
                                       row[2].rjust(widths[2]), row[3].rjust(widths[3]), row[4]]).rstrip())
    return "\n".join(lines)
