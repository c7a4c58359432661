"""main(): one run from its command line to its exit code (the --report file, the signals,
the one-line errors), and what ``scripts/lapis_batch.py`` adds as a program: the relay that
keeps a closed stdout pipe from stopping the run."""

import os
import signal
import stat
import subprocess
import sys

from . import outputs, report, signals
from .cli import parse_args
from .common import EXIT_FAILED, EXIT_OK, EXIT_USAGE, BatchError, _plural
from .jobs import WORKER_FLAG, worker_main
from .report import _check_report_path, _report_path, _stderr_line, write_report
from .runs import run
from .signals import _HELD_SIGNALS, _stop_on

#: The relay between this process (and its --jobs workers) and a stdout pipe (see _relay_stdout).
_RELAY = """\
import os, signal
signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C and SIGTERM are for the run, which still has
signal.signal(signal.SIGTERM, signal.SIG_IGN)  # lines to send: the relay ends when the run closes the pipe
reader_gone = False
while True:
    data = os.read(0, 65536)
    if not data:
        break
    while data and not reader_gone:
        try:
            data = data[os.write(1, data):]
        except BrokenPipeError:
            reader_gone = True  # (from now on only drain)
raise SystemExit(3 if reader_gone else 0)
"""


def _relay_stdout():
    """When stdout is a pipe, put a relay process between it and this process; returns the relay or None.

    A reader that goes away (``lapis_batch.py ... | head -1``) must stop the printing, not the run.
    Python would raise BrokenPipeError at the next progress line, and Blender 5's importers and
    exporters, which print with C++ ``fmt``, abort the whole process (SIGABRT, nothing written).
    The relay copies everything written to file descriptor 1 (this script's lines, Blender's, the
    workers') to the real stdout; once that fails it just drains, so no writer here ever sees the
    closed pipe. Errors go to stderr as always, and the exit code is the run's.
    """
    try:
        mode = os.fstat(1).st_mode
        if not (stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode)):
            return None  # a terminal or a file: nothing can close under us
        if not os.path.basename(sys.executable).lower().startswith("python"):
            return None  # (a relay that cannot start would close the pipe itself)
        sys.stdout.flush()
        relay = subprocess.Popen([sys.executable, "-I", "-S", "-c", _RELAY], stdin=subprocess.PIPE,
                                 stderr=subprocess.DEVNULL)
    except (OSError, ValueError):
        return None  # (no relay: printing to a closed pipe fails as it did before)
    relay.real_stdout = os.dup(1)
    relay.real_stderr = None
    try:
        same = os.path.samestat(os.fstat(1), os.fstat(2))
    except OSError:
        same = False
    if same:  # 2>&1: errors through the relay too, or they would overtake the lines before them
        sys.stderr.flush()
        relay.real_stderr = os.dup(2)
        os.dup2(relay.stdin.fileno(), 2)
    os.dup2(relay.stdin.fileno(), 1)
    relay.stdin.close()
    return relay


def _end_relay(relay):
    """Let the relay pass on the rest and finish, then give this process its stdout back (or
    /dev/null once the reader has gone: Blender's own messages at exit could abort it there)."""
    sys.stdout.flush()
    if relay.real_stderr is not None:
        sys.stderr.flush()
        os.dup2(relay.real_stderr, 2)
        os.close(relay.real_stderr)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)  # this process's last end of the relay's pipe: the relay reads to the end
    os.close(devnull)
    try:
        reader_gone = relay.wait(60) != 0
    except subprocess.TimeoutExpired:  # a reader that does not read (a paused pager): it goes on alone
        reader_gone = True
    if not reader_gone:
        os.dup2(relay.real_stdout, 1)
    elif relay.real_stderr is not None:  # the same closed pipe: whatever exits print goes nowhere
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 2)
        os.close(devnull)
    os.close(relay.real_stdout)


def _stopped():
    """The line of a run a signal stopped (SIGTERM: "terminated", SIGINT: "interrupted"); returns
    its exit code."""
    with signals._signals_dropped():  # (a second Ctrl-C cut it short, with a traceback)
        n = len(outputs._files_written)
        done = f"; {_plural(n, 'file')} of the finished work {'was' if n == 1 else 'were'}" if n else ""
        stopped = "terminated" if signals._signalled == signal.SIGTERM else "interrupted"
        _stderr_line(f"lapis_batch: {stopped} (nothing of the unfinished work was written{done})")
        return 128 + signal.SIGTERM if signals._signalled == signal.SIGTERM else 130


def main(argv=None):
    if argv is None:
        from _lapis import in_blender_binary, script_args

        argv = script_args()
        if not argv and in_blender_binary() and "--" not in sys.argv:
            print("lapis_batch: error: put the script's arguments after '--': blender --background "
                  "--python scripts/lapis_batch.py -- INPUT ... (see -- --help)", file=sys.stderr, flush=True)
            return EXIT_USAGE
    signal.signal(signal.SIGTERM, _stop_on)
    signal.signal(signal.SIGINT, _stop_on)  # (as Python's own, but held off by _signals_held too)
    worker = argv[:1] == [WORKER_FLAG] and len(argv) == 2
    report_path = None if worker else _report_path(argv)
    code = EXIT_FAILED
    try:
        if worker:
            return worker_main(argv[1])
        if report_path:
            _check_report_path(report_path)  # (before any work: not found out after the outputs)
            report._report = {"warnings": [], "errors": [], "inputs": []}
            # (the report of a run killed while it wrote it left its temporary file there)
            outputs.remove_dead_temporaries(os.path.dirname(os.path.abspath(report_path)))
        plan = parse_args(argv)
        if report_path:  # (a killed run must not leave an earlier run's report, saying exit code 0)
            report._report["planned"] = [inp.path for inp in plan.inputs]
            try:
                write_report(report_path, None, "running")
            except OSError as error:
                raise BatchError(f"cannot write the report {report_path}: {error.strerror or error}") from None
        code = run(plan)
    except SystemExit as done:  # --help
        code = done.code if isinstance(done.code, int) else EXIT_OK
    except BatchError as error:
        with signals._signals_dropped():  # (a held one is honoured below)
            _stderr_line(f"lapis_batch: error: {error}")
        code = error.code
        try:
            # A signal held off through a commit that then failed (all or nothing): the run was
            # stopped all the same, and a scheduler must see that it was.
            signals._honour_held_signal()
        except KeyboardInterrupt:
            code = _stopped()
    except KeyboardInterrupt:
        code = _stopped()
    except Exception as error:  # a bug: still one line, unless asked for the traceback
        if os.environ.get("LAPIS_DEBUG"):
            raise
        _stderr_line(f"lapis_batch: internal error: {type(error).__name__}: {error} "
                     "(set LAPIS_DEBUG=1 for the traceback)")
        code = EXIT_FAILED
    if report_path and report._report is not None:
        with signals._signals_dropped():  # (the run is over: a signal would leave the report unwritten)
            try:
                write_report(report_path, code)
            except OSError as error:
                print(f"lapis_batch: error: cannot write the report {report_path}: {error.strerror or error}",
                      file=sys.stderr, flush=True)
                code = code or EXIT_FAILED
    return code


def run_as_script():
    """``scripts/lapis_batch.py`` run as a program: :func:`main` behind the stdout relay, then
    exit with its code."""
    relay = None if WORKER_FLAG in sys.argv else _relay_stdout()  # (a worker writes to its parent's)
    code = main()
    # The run is over (its report written): a signal now would only turn its exit code into -15 or a
    # traceback. Ignored, not blocked: a mask holds this thread only, and inside a Blender binary its
    # own threads, started before the script, would take the signal to Python's handler.
    for signum in _HELD_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)
    sys.stdout.flush()
    sys.stderr.flush()
    if relay is not None:
        _end_relay(relay)
    if code:
        sys.exit(code)
