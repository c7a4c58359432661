"""--jobs: worker processes, one Blender each. The parent's :class:`WorkerPool` sends each an
input at a time as a JSON line on stdin and reads its ``result-<i>.json`` from the job folder;
:func:`worker_main` is the worker's side."""

import contextlib
import glob
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

from . import outputs, report, signals
from .cli import Plan
from .common import EXIT_OK, PROCESS_TAG, _temporary_mark
from .inputs import Input
from .outputs import Claims, _process_runs
from .report import _logger, _report_done, _stderr_line
from .session import _open_session, process_one
from .signals import _honour_held_signal, _signals_held

WORKER_FLAG = "--lapis-worker"
#: What a worker runs: the batch script beside this package (its entry point, which puts the
#: package on sys.path; the package's own files are not scripts).
ENTRY_SCRIPT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "lapis_batch.py")


def worker_command(job_dir, script=None):
    """The command line of one worker: the batch script again, in a new Blender of the same kind.

    Under the bpy module ``sys.executable`` is the Python that has it; inside a Blender binary
    ``sys.executable`` is Blender's bundled Python (no bpy there), so the binary itself is run.
    """
    script = os.path.abspath(script or ENTRY_SCRIPT)
    bpy = sys.modules.get("bpy")
    binary = getattr(getattr(bpy, "app", None), "binary_path", "") if bpy is not None else ""
    if binary:
        return [binary, "--background", "--factory-startup", "--python-exit-code", "1",
                "--python", script, "--", WORKER_FLAG, job_dir]
    return [sys.executable, script, WORKER_FLAG, job_dir]


class WorkerPool:
    """Up to ``workers`` long-lived worker processes, fed one input at a time over stdin.

    Each worker writes ``started-<i>`` in the job folder as it takes input ``i``, and
    ``result-<i>.json`` when it is done (its outputs are committed by then); the worker's progress
    lines go to this process's stdout as they come. A worker that dies fails only the input it
    was on: its temporary files are removed here (they carry its pid), and a new worker takes the
    next input. An input it had not started when a signal stopped it (once it had sent its last
    input's record, or while its Blender started) is "not run". Once a signal stops this process,
    no worker is sent another input (:attr:`stopped`, checked as each is sent), the workers are
    stopped (also one that was starting then) and their inputs left to the report: "interrupted"
    if started, else "not run". Another signal meanwhile (a second Ctrl-C) waits until that and
    the clean-up are done.
    """

    def __init__(self, plan, workers, log):
        self.plan, self.workers, self.log = plan, workers, log
        self.lock = threading.Lock()
        self.pending = []
        self.records = None
        self.job_dir = None
        self.procs = []
        self.stopped = False  # set (under the lock) once the run stops: no worker gets another input
        self.existing = set()  # output folders that existed before the run

    def run(self, todo, records):
        self.records = records
        self.pending = list(todo)
        for i in todo:
            folder = os.path.abspath(self.plan.folder(self.plan.inputs[i]))
            while folder not in self.existing and os.path.isdir(folder):
                self.existing.add(folder)
                folder = os.path.dirname(folder)
        remove_dead_job_folders()
        # (once here, not in each worker: what killed runs left in the output folders, see remove_dead_temporaries)
        for folder in sorted({os.path.abspath(self.plan.folder(self.plan.inputs[i])) for i in todo}):
            outputs.remove_dead_temporaries(folder)
        self.job_dir = tempfile.mkdtemp(prefix=f"{_JOB_PREFIX}{PROCESS_TAG}-{os.getpid()}-")
        # (each slot's end, not Thread.join: on Python 3.11 a join that Ctrl-C cut short takes its
        # thread for ended, and the next join returns at once, the thread still running)
        ended = [threading.Event() for _ in range(self.workers)]
        stopping = False
        try:
            with open(os.path.join(self.job_dir, "plan.json"), "w") as handle:
                json.dump(self.plan.to_json(), handle)
            for k in range(self.workers):
                threading.Thread(target=self._slot_then, args=(k, ended[k]), daemon=True).start()
            for event in ended:
                while not event.wait(0.2):  # short waits: Ctrl-C reaches the main thread
                    pass
        except BaseException:
            stopping = True
            raise
        finally:
            # A second Ctrl-C (or a SIGTERM after it) waits until this is done: it cut the stopping
            # short, and the clean-up, so that workers went on writing after the run had stopped and
            # their temporary files, the new folders and the job folder were left. It is honoured
            # after, as any held signal (a stopped run exits as stopped all the same).
            with _signals_held():
                if stopping:
                    self._stop_workers(ended)
                # (no worker runs any more)
                self._remove_empty_new_folders(todo)
                shutil.rmtree(self.job_dir, ignore_errors=True)  # (plan, results, the workers' claims)

    def _stop_workers(self, ended):
        """The run is stopping: no worker gets another input, those at work are stopped (they
        discard their staged files, SIGTERM), and their slots end (each removes what its worker
        left: :meth:`_clean_after_crash`)."""
        with self.lock:  # (a worker started from now on stops itself: see _spawn)
            self.stopped = True
            self.pending.clear()
            procs = list(self.procs)
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()
        for proc in procs:
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
        for event in ended:  # (they look in the job folder for what their worker started)
            event.wait(5)

    def _next(self):
        with self.lock:
            return self.pending.pop(0) if self.pending else None

    def _spawn(self, k, generation):
        err = open(os.path.join(self.job_dir, f"worker-{k}-{generation}.err"), "w+b")
        proc = subprocess.Popen(worker_command(self.job_dir), stdin=subprocess.PIPE, stdout=None, stderr=err,
                                text=True, bufsize=1)
        proc.lapis_err = err
        with self.lock:
            self.procs.append(proc)
            stopped = self.stopped
        if stopped:  # (the run stopped while it started: it was not among the workers stopped then)
            proc.terminate()
        return proc

    def _slot_then(self, k, ended):
        try:
            self._slot(k)
        finally:
            ended.set()

    def _slot(self, k):
        proc, generation = None, 0
        while True:
            i = self._next()
            if i is None or signals._signalled is not None:  # (a stopped run sends no more inputs)
                break
            inp = self.plan.inputs[i]
            if proc is None:
                generation += 1
                proc = self._spawn(k, generation)
            result = os.path.join(self.job_dir, f"result-{i}.json")
            start = time.perf_counter()
            with self.lock:  # (a signal the run has had by now keeps the input from the worker)
                if self.stopped or signals._signalled is not None:
                    break
                report._in_progress.add(inp.path)
                try:
                    proc.stdin.write(json.dumps({"index": i, "path": inp.path, "subdir": inp.subdir}) + "\n")
                    proc.stdin.flush()
                except OSError:
                    pass  # it died already: reported below
            while not os.path.exists(result) and proc.poll() is None:
                time.sleep(0.02)
            if os.path.exists(result):
                with open(result) as handle:
                    record = json.load(handle)
            else:
                started = os.path.exists(os.path.join(self.job_dir, f"started-{i}"))
                stopped = not started and proc.wait() in _STOPPED
                record = {"input": inp.path, "status": "not run" if stopped else "FAILED", "vertices": None,
                          "outputs": [], "seconds": 0.0 if stopped else time.perf_counter() - start,
                          "error": self._crash_message(proc, inp, started)}
                for kept in self._clean_after_crash(proc.pid, inp):  # (killed as it renamed its outputs)
                    record["error"] += f"; {kept}"
                proc.lapis_err.close()
                proc = None
                if signals._signalled is not None:  # (the signal reached the worker too: the report says it)
                    if not started:
                        with self.lock:
                            report._in_progress.discard(inp.path)
                    continue
            with self.lock:
                if record["status"] == "ok":
                    outputs._files_written.extend(record["outputs"])
                for warning in record.get("warnings", ()):
                    _stderr_line(warning)
                self.records[i] = record
                report._in_progress.discard(inp.path)
                _report_done(self.log, i, self.records, len(self.records))
        if proc is not None:
            try:
                proc.stdin.close()
            except OSError:
                pass
            proc.wait()
            proc.lapis_err.close()

    @staticmethod
    def _crash_message(proc, inp, started=True):
        code = proc.wait()
        if code < 0:
            try:
                how = f"was killed by {signal.Signals(-code).name}"
            except ValueError:
                how = f"was killed by signal {-code}"
        else:
            how = f"exited with code {code}"
        proc.lapis_err.seek(0)
        lines = [line.strip() for line in proc.lapis_err.read().decode("utf-8", "replace").splitlines()
                 if line.strip()]
        last = f": {lines[-1]}" if lines else ""
        when = "while processing it" if started else "before it started it"
        return f"{inp.path}: the worker process {how} {when}{last}"

    def _clean_after_crash(self, pid, inp):
        """Remove what the dead worker staged for ``inp``; returns what it left of a commit that it
        did not finish (:func:`outputs.kept_aside_left`: the earlier files of outputs, kept aside,
        which are never removed). The folders it made are removed at the end of the run if still
        empty (now, another worker may be about to write into them)."""
        folder = os.path.abspath(self.plan.folder(inp))
        for tmp in glob.glob(os.path.join(glob.escape(folder), f".*.{_temporary_mark(pid)}-*")):
            with contextlib.suppress(OSError):
                os.remove(tmp)
        claims = os.path.join(self.job_dir, "claims")  # (none of its files was written)
        for name in glob.glob(os.path.join(glob.escape(claims), "*")):
            with contextlib.suppress(OSError):
                if "." not in os.path.basename(name) and Claims._read_claim(name) == inp.path:
                    os.remove(name)
        return outputs.kept_aside_left(folder, pid)

    def _remove_empty_new_folders(self, todo):
        """Once no worker runs: the output folders this run made that stayed empty (failed inputs)."""
        for i in todo:
            folder = os.path.abspath(self.plan.folder(self.plan.inputs[i]))
            while folder not in self.existing and os.path.isdir(folder):
                try:
                    os.rmdir(folder)
                except OSError:
                    break
                folder = os.path.dirname(folder)


#: How a worker that a signal stopped ends: its exit code (see :func:`main.main`), or the signal's.
_STOPPED = {128 + signal.SIGTERM, 128 + signal.SIGINT, -signal.SIGTERM, -signal.SIGINT}

#: A --jobs run's folder for its plan, results and claims: ``lapis-batch-<tag>-<pid>-<random>``
#: in the temporary folder (TMPDIR), removed at the end of the run.
_JOB_PREFIX = "lapis-batch-"
_JOB_FOLDER = re.compile(r"lapis-batch-(?P<tag>[0-9a-f]{8})-(?P<pid>[0-9]+)-[^/]+")


def remove_dead_job_folders(root=None):
    """Remove the job folders (:data:`_JOB_FOLDER`) of --jobs runs that were killed (SIGKILL: no
    clean-up of their own), as :func:`outputs.remove_dead_temporaries` does their staged files: this host
    and pid namespace's, whose process is gone and that no process names on its command line (a
    killed run's workers finish the input they are on). Linux reads /proc for that; elsewhere
    the pid alone decides. POSIX only."""
    root = root or tempfile.gettempdir()
    if os.name != "posix":
        return
    try:
        names = os.listdir(root)
    except OSError:
        return
    dead = [os.path.join(root, name) for name in names if (match := _JOB_FOLDER.fullmatch(name))
            and match["tag"] == PROCESS_TAG and not _process_runs(int(match["pid"]))]
    if dead and os.path.isdir("/proc"):
        for pid in os.listdir("/proc"):
            if not dead:
                break
            if not pid.isdigit():
                continue
            try:
                with open(f"/proc/{pid}/cmdline", "rb") as handle:
                    cmdline = handle.read()
            except OSError:
                continue
            dead = [folder for folder in dead if os.fsencode(folder) not in cmdline]
    for folder in dead:
        shutil.rmtree(folder, ignore_errors=True)


def worker_main(job_dir):
    """A worker: read the plan, then process the inputs it is sent on stdin, one JSON line each."""
    outputs._IN_WORKER = True
    with open(os.path.join(job_dir, "plan.json")) as handle:
        plan = Plan.from_json(json.load(handle))
    log = _logger(plan)
    session = _open_session(plan, log)
    claims = Claims(os.path.join(job_dir, "claims"))  # (shared with the other workers)
    try:
        for line in sys.stdin:
            if not line.strip():
                continue
            task = json.loads(line)
            # (what tells the parent, if this process stops from now on, that the input was tried)
            open(os.path.join(job_dir, f"started-{task['index']}"), "w").close()
            report._warnings, report._line_prefix = [], f"{task['path']}: "
            record = process_one(session, plan, Input(task["path"], task["subdir"]), log, claims)
            record["warnings"], report._warnings, report._line_prefix = report._warnings, None, ""
            path = os.path.join(job_dir, f"result-{task['index']}.json")
            with open(path + ".tmp", "w") as handle:
                json.dump(record, handle)
            os.replace(path + ".tmp", path)
            _honour_held_signal()  # (one that came while its outputs were renamed: the parent has them now)
    finally:
        session.close()
    return EXIT_OK
