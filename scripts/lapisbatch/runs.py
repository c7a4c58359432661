"""The two ways a plan runs: all inputs or nothing (:func:`run_transaction`), or each input on
its own, in this process or in worker processes (:func:`run_independent`)."""

import os
import time

from . import report
from .common import EXIT_FAILED, EXIT_OK, OUTPUT_FORMATS, VALUE_FORMATS, BatchError, _plural
from .inputs import _has_magic, check_inputs
from .jobs import WorkerPool
from .outputs import Claims, Outputs
from .report import _logger, _report_done, _stderr_line, summary_table
from .session import _open_session, process_one, run_input
from .signals import _honour_held_signal, _signals_held
from .steps import _one_ended_range, resolve_steps


def run(plan):
    """Run the plan; returns the exit code (raises BatchError for a failed all-or-nothing run)."""
    if plan.skipped:
        n = len(plan.skipped)
        _logger(plan)(f"lapis: left out {n} mesh file{'s' if n != 1 else ''} in the output folder {plan.out_dir} "
                      "(an earlier run's outputs; name them to read them)")
    if "obj" in plan.formats and any(step.operator for step in plan.steps):
        # (progress, not a warning: the OBJ is as Blender writes it, but the next stage may assume more)
        _logger(plan)("lapis: note: OBJ outputs keep 6 decimals per coordinate, the values beside them "
                      "describe the float32 positions (PLY keeps those exactly)")
    if plan.independent:
        return run_independent(plan)
    return run_transaction(plan)


def run_transaction(plan):
    """All inputs or nothing, in this process: stops at the first failure, and then writes nothing."""
    log = _logger(plan)
    check_inputs(plan.inputs)
    session = _open_session(plan, log)
    total = time.perf_counter()
    outputs = Outputs()
    records = []
    if report._report is not None:  # (all or nothing: written only once every input is done)
        report._report.update(inputs=records, committed=False)
    try:
        for inp in plan.inputs:
            start, stats, before = time.perf_counter(), {}, len(outputs.staged)
            report._in_progress.add(inp.path)
            try:
                run_input(session, plan, inp, outputs, log, stats)
            except BatchError as error:
                records.append({"input": inp.path, "status": "FAILED", "vertices": stats.get("vertices"),
                                "seconds": time.perf_counter() - start, "outputs": [], "error": str(error)})
                records += [{"input": rest.path, "status": "not run", "vertices": None, "seconds": 0.0,
                             "outputs": []} for rest in plan.inputs[len(records):]]
                raise
            records.append({"input": inp.path, "status": "ok", "vertices": stats.get("vertices"),
                            "seconds": time.perf_counter() - start,
                            "outputs": [final for final, _ in outputs.staged[before:]]})
            report._in_progress.discard(inp.path)
            if stats.get("dropped_vertices"):
                records[-1]["dropped_vertices"] = stats["dropped_vertices"]
        written = outputs.commit(log, hold=True)
        if report._report is not None:
            report._report["committed"] = True
        _honour_held_signal()  # (one that came during the renames: they are all done, and reported)
    finally:
        outputs.discard()
        session.close()
    seconds = time.perf_counter() - total
    log(f"lapis: {len(written)} file{'s' if len(written) != 1 else ''} written in {seconds:.2f} s")
    if len(records) > 1:
        print(summary_table(records, plan.out_dir), flush=True)
    print(f"Outputs in {os.path.abspath(plan.out_dir)}", flush=True)
    return EXIT_OK


def run_independent(plan):
    """Each input on its own (--keep-going, --jobs): failures are reported, the others go on."""
    log = _logger(plan)
    total = time.perf_counter()
    records = [None] * len(plan.inputs)
    if report._report is not None:  # (filled as inputs finish: a run stopped halfway reports what it did)
        report._report["inputs"] = records
    for i, inp in enumerate(plan.inputs):
        if inp.problem:
            records[i] = {"input": inp.path, "status": "FAILED", "vertices": None, "seconds": 0.0,
                          "outputs": [], "error": inp.problem}
    todo = [i for i, record in enumerate(records) if record is None]
    workers = min(plan.jobs, len(todo))
    try:
        if workers > 1:
            if any(step.deferred or _one_ended_range(step) for step in plan.steps):  # a usage error must
                with _signals_held():  # (as in Session)
                    import bpy  # noqa: F401  (stop the run before any work; only for what the table cannot say)
                    from _lapis import ensure_lapis

                    ensure_lapis()
                resolve_steps(plan.steps, bpy)
            WorkerPool(plan, workers, log).run(todo, records)
        elif todo:
            session = _open_session(plan, log)
            claims = Claims()
            try:
                for i in todo:
                    report._in_progress.add(plan.inputs[i].path)
                    records[i] = process_one(session, plan, plan.inputs[i], log, claims)
                    report._in_progress.discard(plan.inputs[i].path)
                    _report_done(log, i, records, len(records))
                    _honour_held_signal()  # (one that came while its outputs were renamed into place)
            finally:
                session.close()
    except KeyboardInterrupt:  # a signal stopped the run: the inputs that failed before it still say why
        for record in _failures(plan, records):
            _stderr_line(f"lapis_batch: error: {record['error']}")
        raise
    failed = _failures(plan, records)
    not_run = sum(r["status"] == "not run" for r in failed)  # (a signal stopped their --jobs worker first)
    print(summary_table(records, plan.out_dir), flush=True)
    n = sum(len(r['outputs']) for r in records)
    print(f"lapis: {len(records) - len(failed)} ok, {len(failed) - not_run} FAILED, "
          + (f"{not_run} not run, " if not_run else "")
          + f"{_plural(n, 'file')} written in {time.perf_counter() - total:.2f} s "
          f"({workers if workers > 1 else 1} process{'es' if workers > 1 else ''})", flush=True)
    if n:  # (every input failed: no folder to point to, it may not even exist)
        print(f"Outputs in {os.path.abspath(plan.out_dir)}", flush=True)
    for record in failed:
        _stderr_line(f"lapis_batch: error: {record['error']}")
    return EXIT_FAILED if failed else EXIT_OK


def _failures(plan, records):
    """The records of the inputs that failed (of those done: a stopped run has None for the others),
    each error completed with the files an earlier run left under the input's name
    (:func:`_earlier_outputs_note`)."""
    done = [record for record in records if record is not None]
    # (an input that failed on another's output name: that file is this run's, not an earlier run's)
    written = {os.path.abspath(path) for record in done for path in record["outputs"]}
    for inp, record in zip(plan.inputs, records):
        if record is not None and record["status"] != "ok":
            record["error"] = (record["error"] or "") + _earlier_outputs_note(plan, inp, written)
    return [record for record in done if record["status"] != "ok"]


def earlier_outputs(plan, inp):
    """Files in the output folder named as ``inp``'s outputs are (<stem>.*, .ply .obj .blend .npy
    .csv) for a failed input: this run wrote none for it, so they are an earlier run's.

    Not those of another input of this run whose stem extends this one's (<stem>.x.ply is input
    <stem>.x's). They are listed, not removed: they may be wanted (a good result of yesterday).
    """
    if _has_magic(inp.path) or os.path.isdir(inp.path):
        return []  # a pattern or folder without mesh files: no outputs of its own
    folder, stem = plan.folder(inp), plan.base_name(inp.path)
    others = [plan.base_name(other.path) + "." for other in plan.inputs
              if other is not inp and plan.folder(other) == folder and not _has_magic(other.path)
              and plan.base_name(other.path).startswith(stem + ".")]
    try:
        names = os.listdir(folder)
    except OSError:
        return []
    extensions = {f".{ext}" for ext in OUTPUT_FORMATS + VALUE_FORMATS}
    # (--out the inputs' own folder: an input itself, part.obj or part.blend, is no one's output)
    inputs = {os.path.realpath(other.path) for other in plan.inputs if not other.problem or other is inp}
    return sorted(name for name in names
                  if name.startswith(stem + ".") and os.path.splitext(name)[1].lower() in extensions
                  and not any(name.startswith(other) for other in others)
                  and os.path.isfile(os.path.join(folder, name))
                  and os.path.realpath(os.path.join(folder, name)) not in inputs)


def _earlier_outputs_note(plan, inp, written=()):
    """" (an earlier run's b.ply, b.csv are still in out/)", or "" (see :func:`earlier_outputs`)."""
    names = [name for name in earlier_outputs(plan, inp)
             if os.path.abspath(os.path.join(plan.folder(inp), name)) not in written]
    if not names:
        return ""
    shown = ", ".join(names) if len(names) <= 4 else f"{', '.join(names[:3])} and {len(names) - 3} more"
    where = os.path.join(plan.folder(inp), "")  # "out/"
    return f" (an earlier run's {shown} {'is' if len(names) == 1 else 'are'} still in {where})"
