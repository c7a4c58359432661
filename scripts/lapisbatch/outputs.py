"""Output files: staged under hidden temporary names and renamed into place together
(:class:`Outputs`), claimed so that no input writes another's (:class:`Claims`), left-over
temporaries of killed runs removed; the .npy and .csv writers, and the checks that Blender's
exporters wrote a whole file."""

import contextlib
import errno
import hashlib
import os
import shlex
import signal
import sys

from . import report
from .common import (PROCESS_TAG, VALUE_ATTRIBUTES, BatchError, _KEPT, _TEMPORARY, _longest_name, _plural,
                     _temporary_name)
from .inputs import _PLY_TYPES
from .signals import _signals_held

#: True in a --jobs worker process (see :meth:`Outputs.discard`).
_IN_WORKER = False

#: The files this process (and its --jobs workers) renamed into place: the "terminated" line counts them.
_files_written = []


class Outputs:
    """Outputs of one transaction (the whole run, or one input): written as temporary files next
    to their targets (``stage``), renamed into place together at the end (``commit``), or removed
    (``discard``).

    A failed transaction leaves no output file, partial or complete, and no temporary file.
    Temporary names are ``.<stem>.lapis-tmp-<tag>-<pid>-<k><ext>`` (:func:`common._temporary_name`):
    if the process dies, the parent of a worker removes them by its pid, and a killed single
    process's are removed by the next run (:func:`remove_dead_temporaries`).
    """

    def __init__(self, claims=None):
        self.staged = []   # (final path, temporary path)
        self.created = []  # folders this run made, deepest first
        self.claims = claims if claims is not None else Claims()
        self.claimed = []  # (final path, input): given back if the transaction fails

    def stage(self, items, owner):
        """Write ``items`` [(final path, writer)] of the input ``owner`` as temporary files."""
        for final, writer in items:
            folder, name = os.path.split(os.path.abspath(final))
            self.claims.claim(final, owner)
            self.claimed.append((final, owner))
            if any(os.path.abspath(done) == os.path.abspath(final) for done, _ in self.staged):
                raise BatchError(f"{owner}: two of its outputs would be written to {final}")
            self._make_folder(folder)
            remove_dead_temporaries(folder)
            tmp = os.path.join(folder, _temporary_name(folder, name, len(self.staged)))
            self.staged.append((final, tmp))
            try:
                writer(tmp)
            except OSError as error:
                raise BatchError(f"cannot write {final}: {error.strerror or error}") from None
            except BatchError as error:  # an exporter's message names the temporary file
                raise BatchError(str(error).replace(tmp, final), error.code) from None
            if not os.path.isfile(tmp):
                raise BatchError(f"cannot write {final}: the exporter wrote nothing")
            _test_crash_hook(name)
        return len(items)

    def commit(self, log, hold=False):
        """Rename the staged files into place; returns their final paths. All or nothing: a rename
        that fails (a folder made read-only, a folder put in an output's place meanwhile) undoes
        those before it, and the files they replaced are put back (each is kept under a temporary
        name until every rename is done: :func:`_keep_aside`). SIGTERM and SIGINT wait until the
        last rename; with ``hold`` until the caller, having kept the record of what was written,
        calls :func:`signals._honour_held_signal` (the run's own commits: without it, a signal
        between the renames and that record made the report say nothing was written). Without
        ``hold`` (a test's commit) they are let go at the end."""
        with _signals_held(defer=True, keep=hold):
            for final, _ in self.staged:  # before any rename: all or nothing
                if os.path.isdir(final):
                    raise BatchError(f"cannot write {final}: a folder of that name is in the way")
            done = []  # (final path, the file it replaced, kept aside, or None)
            for k, (final, tmp) in enumerate(self.staged):
                aside = None
                try:
                    aside = _keep_aside(final, len(self.staged) + k)
                    os.replace(tmp, final)
                except OSError as error:
                    raise BatchError(_failed_commit(final, tmp, error, done, aside)) from None
                done.append((final, aside))
                _test_crash_hook(os.path.basename(final), "commit")
            for _, aside in done:  # (all in place: the replaced files go)
                if aside is not None:
                    with contextlib.suppress(OSError):
                        os.remove(aside)
            written = [final for final, _ in done]
            for final in written:
                _files_written.append(final)
                log(f"  wrote {final}")
            self.staged, self.created, self.claimed = [], [], []
        for final in written:  # (still held: until the caller has kept its record)
            _test_crash_hook(os.path.basename(final), "committed")
        return written

    def discard(self):
        """Remove the staged files, give back the claims, remove the folders made (if empty).
        SIGTERM and SIGINT wait till the end, and then until the caller honors them
        (:func:`signals._honour_held_signal`; as a commit's): a second Ctrl-C, as the first one's
        KeyboardInterrupt goes through here, left temporary files."""
        with _signals_held(defer=True):
            for _, tmp in self.staged:
                if os.path.exists(tmp):
                    os.remove(tmp)
            # A failed input writes none of its files: holding their names would fail another input
            # that writes one of them for nothing.
            for final, owner in self.claimed:
                self.claims.release(final, owner)
            self.claimed = []
            # A --jobs worker leaves the folders: another worker may be about to write into them
            # (the parent removes the empty ones at the end of the run).
            for folder in self.created if not _IN_WORKER else ():
                try:
                    os.rmdir(folder)  # only if still empty
                except OSError:
                    pass
            self.staged, self.created = [], []

    def _make_folder(self, folder):
        missing = []
        while not os.path.isdir(folder):
            missing.append(folder)
            folder = os.path.dirname(folder)
        path = folder
        try:
            for path in reversed(missing):
                try:
                    os.mkdir(path)
                except FileExistsError:  # another --jobs worker made it just now
                    if not os.path.isdir(path):
                        raise
                    continue
                self.created.insert(0, path)
        except OSError as error:
            raise BatchError(f"cannot create folder {path}: {error.strerror or error}") from None


def _keep_aside(final, k):
    """Keep the file ``final`` a commit is about to replace under a temporary name (k-th of the
    commit), to put it back if a later rename fails; returns that name, or None if there is no
    such file. A hard link, so that ``final`` is never missing meanwhile; moved aside where the
    file system has none. Never in place of a kept file a killed run left (whose pid this process
    has now). Raises OSError if neither can be done (the folder is read-only)."""
    if not os.path.lexists(final):
        return None
    if os.path.isdir(final):  # (made since the check: never moved aside, as an output's old file)
        raise IsADirectoryError(errno.EISDIR, "a folder of that name is in the way")
    folder, name = os.path.split(os.path.abspath(final))
    while True:
        aside = os.path.join(folder, _temporary_name(folder, name, k, "kept"))
        try:
            os.link(final, aside, follow_symlinks=False)
            return aside
        except FileExistsError:  # (one a killed run left, whose pid this process has now: never replaced)
            k += 1 << 20
        except (OSError, NotImplementedError):
            break
    while os.path.lexists(aside):
        k += 1 << 20
        aside = os.path.join(folder, _temporary_name(folder, name, k, "kept"))
    os.replace(final, aside)
    return aside


def _failed_commit(final, tmp, error, done, aside):
    """Undo a commit whose rename of ``tmp`` to ``final`` failed with ``error``: the renames
    ``done`` before it, last first (the new file removed, or the one it replaced put back), and
    ``final``'s ``aside`` (:func:`_keep_aside`). Returns the error message: what failed, and that
    nothing was changed, or what could not be put back."""
    if isinstance(error, FileNotFoundError) and not os.path.exists(tmp):
        why = f"its temporary file {os.path.basename(tmp)} was removed meanwhile (by another program)"
    else:
        why = error.strerror or str(error)
    n, undo = len(done), list(done)
    if aside is not None and not os.path.lexists(final):  # (moved aside, not linked: put back too)
        undo.append((final, aside))
    elif aside is not None:
        with contextlib.suppress(OSError):
            os.remove(aside)
    left = []  # (final path, where the file it replaced is, or None)
    for path, old in reversed(undo):
        try:
            if old is None:
                os.remove(path)
            else:
                os.replace(old, path)
        except OSError:
            left.append((path, old))
    message = f"cannot write {final}: {why}"
    if not left:
        undone = f" (the {_plural(n, 'file')} renamed into place before it {'was' if n == 1 else 'were'} taken back)"
        return message + "; no output was changed" + (undone if n else "")
    names = "; ".join(f"{path} is this run's: remove it by hand" if old is None else
                      f"{path}'s earlier file is kept as {old}, which no run removes: {_put_back(old, path)}"
                      for path, old in reversed(left))
    return message + f"; and {_plural(len(left), 'file')} could not be taken back ({names})"


def _put_back(kept, final):
    """How to put the earlier file ``kept`` aside back in ``final``'s place: the command."""
    return f"put it back with mv -- {shlex.quote(kept)} {shlex.quote(final)}"


def kept_aside_left(folder, pid=None):
    """The earlier files of outputs that a commit kept aside in ``folder`` (:func:`_keep_aside`,
    :data:`common._KEPT`) and its process left there: those of processes of this host that no
    longer run, or those of ``pid`` (a --jobs worker that died). Such a commit did not finish:
    it was killed between its renames (SIGKILL, the OOM killer, a power cut), or a rename failed
    and one it had done could not be taken back. The file kept aside may then be the only copy
    of what the output held before, so it is never removed, but for one that is still the
    output's own file (a hard link made just before a rename that never came: nothing is lost).
    Returns a message for each of the others: what it is, and how to put it back."""
    try:
        names = os.listdir(folder)
    except OSError:
        return []
    messages = []
    for name in sorted(names):
        match = _KEPT.fullmatch(name)
        if match is None or match["tag"] != PROCESS_TAG or (
                int(match["pid"]) != pid if pid is not None else _process_runs(int(match["pid"]))):
            continue
        kept, final = os.path.join(folder, name), _kept_for(folder, name, match, names)
        if final is not None and _same_file(kept, final):
            with contextlib.suppress(OSError):
                os.remove(kept)
            continue
        what = f"the earlier {final}" if final is not None else \
            f"the earlier file of an output in {folder} whose name starts with {match['stem']!r} (its name cut short)"
        if final is None:
            now, how = "", "put it back under that name by hand"
        elif not os.path.lexists(final):
            now, how = f" ({final} is missing)", _put_back(kept, final)
        else:
            now, how = f" ({final} holds a newer file, and that run's other outputs may be new or earlier ones)", \
                f"{_put_back(kept, final)}, or, to keep the newer one, remove it"
        messages.append(f"{kept} is {what}, kept aside by a run (pid {match['pid']}) that did not finish renaming "
                        f"its outputs into place: it was killed, or a rename failed and could not be taken "
                        f"back{now}; no run removes it: {how}")
    return messages


def _kept_for(folder, name, match, names):
    """The path of the output whose earlier file ``name`` is (:data:`common._KEPT` ``match``), or
    None where its stem was cut short (:func:`common._temporary_name`) and no one file fits."""
    final = match["stem"] + (match["ext"] or "")
    if final in names or len(os.fsencode(name)) < _longest_name(folder) - 3:  # (not cut: 3 for a half UTF-8 character)
        return os.path.join(folder, final)
    stem, ext = match["stem"], match["ext"] or ""
    fits = [other for other in names if other.startswith(stem) and other.endswith(ext) and other != name
            and len(other) > len(final) and not _KEPT.fullmatch(other) and not _TEMPORARY.fullmatch(other)]
    return os.path.join(folder, fits[0]) if len(fits) == 1 else None


def _same_file(a, b):
    """Whether the names ``a`` and ``b`` are one file (not following symbolic links)."""
    try:
        first, second = os.lstat(a), os.lstat(b)
    except OSError:
        return False
    return (first.st_dev, first.st_ino) == (second.st_dev, second.st_ino)


class Claims:
    """Which input of the run each output file belongs to, so that no input overwrites another's.

    Names that depend on the file's content (<stem>.<object>.ply of an OBJ or .blend with several
    objects) are known only once it is read, after :func:`cli.parse_args` compared what it could: an
    output is claimed when it is staged, and an input whose output another input claimed first
    fails, none of its files written. With ``folder`` (a --jobs run's job folder) the claims are
    files there, shared by the worker processes: ``os.link`` of a finished file makes a claim
    atomically, so two workers cannot both get the same name.
    """

    def __init__(self, folder=None):
        self.folder = folder
        self.owners = {}  # normalized final path -> input

    def claim(self, final, owner):
        key = os.path.normcase(os.path.abspath(final))
        other = self.owners.get(key)
        if other is None and self.folder is not None:
            other = self._claim_file(key, owner)
        if other is None:
            other = owner
        if other == owner or self.folder is None:  # (a worker's claim file can be released meanwhile)
            self.owners[key] = other
        if other != owner:
            raise BatchError(f"{owner}: its output {final} would also be {other}'s output in this run "
                             "(rename one of them, or give them different --out folders)")

    def release(self, final, owner):
        """Give up ``owner``'s claim of ``final`` (its input failed: the file is not written)."""
        key = os.path.normcase(os.path.abspath(final))
        if self.owners.get(key) != owner:
            return
        del self.owners[key]
        if self.folder is not None:
            name = self._claim_name(key)
            # (no other worker replaces a claim file that exists: what it holds is still ours)
            with contextlib.suppress(OSError):
                if self._read_claim(name) == owner:
                    os.remove(name)

    def _claim_name(self, key):
        return os.path.join(self.folder, hashlib.sha1(key.encode("utf-8", "surrogateescape")).hexdigest())

    @staticmethod
    def _read_claim(name):
        with open(name, encoding="utf-8", errors="surrogateescape") as handle:
            return handle.read()

    def _claim_file(self, key, owner):
        """The input owning ``key`` after trying to claim it for ``owner`` (shared claims)."""
        os.makedirs(self.folder, exist_ok=True)
        name = self._claim_name(key)
        draft = f"{name}.{os.getpid()}"
        with open(draft, "w", encoding="utf-8", errors="surrogateescape") as handle:
            handle.write(owner)
        try:
            while True:
                try:
                    os.link(draft, name)  # fails if another worker claimed it first
                except FileExistsError:
                    pass
                try:
                    return self._read_claim(name)
                except FileNotFoundError:  # released meanwhile (its input failed): try again
                    continue
        finally:
            os.remove(draft)


#: Folders :func:`remove_dead_temporaries` has cleaned in this process.
_swept = set()


def remove_dead_temporaries(folder):
    """Remove the temporary files in ``folder`` (staged outputs, a --report being written) of
    processes that no longer run.

    A --jobs worker that dies is cleaned up after by its parent, but a single process that is
    killed (SIGKILL, the OOM killer, a power cut) leaves its hidden temporary files behind for
    good. Their names (:data:`common._TEMPORARY`) carry the pid and :data:`common.PROCESS_TAG`:
    a file of this host and pid namespace whose process is gone (``os.kill(pid, 0)`` finds no
    such process) is such a leftover; one of a running process (another run writing here now, or
    a pid reused since), or of another host or container (whose pids mean other processes), is
    left alone. Once per folder and process; POSIX only (on Windows ``os.kill`` would terminate
    the process instead of probing it).

    The earlier files of outputs a commit of such a process kept aside are not temporary files:
    a warning says what each is and how to put it back (:func:`kept_aside_left`; in a --jobs
    run, its parent tells them, see :meth:`jobs.WorkerPool.run`).
    """
    if os.name != "posix" or folder in _swept:
        return
    _swept.add(folder)
    try:
        names = os.listdir(folder)
    except OSError:
        return
    for name in names:
        match = _TEMPORARY.fullmatch(name)
        if match is None or match["tag"] != PROCESS_TAG or _process_runs(int(match["pid"])):
            continue
        with contextlib.suppress(OSError):  # (gone already: another run cleaned it meanwhile)
            os.remove(os.path.join(folder, name))
    # (a --jobs run's parent tells those of its output folders, once, before its workers start)
    for message in kept_aside_left(folder) if not _IN_WORKER else ():
        report._warn(message)


def _process_runs(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (OSError, OverflowError):  # another user's process (PermissionError), or not a pid we can ask about
        return True
    return True


def _test_crash_hook(name, point="stage"):
    """Tests only: LAPIS_BATCH_TEST_CRASH=<prefix> kills this process (as a crash would) right after
    staging an output whose file name starts with the prefix, to test the parent's clean-up;
    LAPIS_BATCH_TEST_SIGNAL=TERM sends SIGTERM instead (a scheduler stopping the job), and
    LAPIS_BATCH_TEST_GROUP=1 to the whole process group (the run and its --jobs workers, as a
    scheduler or Ctrl-C does); LAPIS_BATCH_TEST_AT=commit does it right after renaming that output
    into place instead, and LAPIS_BATCH_TEST_AT=committed once all of the commit's renames are done."""
    prefix = os.environ.get("LAPIS_BATCH_TEST_CRASH")
    if prefix and name.startswith(prefix) and os.environ.get("LAPIS_BATCH_TEST_AT", "stage") == point:
        sys.stdout.flush()
        signum = signal.Signals["SIG" + os.environ.get("LAPIS_BATCH_TEST_SIGNAL", "KILL")]
        if os.environ.get("LAPIS_BATCH_TEST_GROUP"):
            os.killpg(os.getpgrp(), signum)
        else:
            os.kill(os.getpid(), signum)


def point_values(mesh, name):
    import numpy as np

    attr = mesh.attributes[name]
    values = np.empty(len(attr.data), dtype=np.float32)
    attr.data.foreach_get("value", values)
    return values


def _is_point_float(mesh, name):
    attr = mesh.attributes.get(name)
    return attr is not None and attr.data_type == "FLOAT" and attr.domain == "POINT"


def _safe(name):
    """An object name usable in a file name."""
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name) or "object"


def _unique_safe_names(names):
    """``{name: file-name part}``, distinct even where :func:`_safe` makes two names alike
    ("Ball A", "Ball_A" -> "Ball_A", "Ball_A-2"), compared without case (macOS, Windows)."""
    parts, taken = {}, set()
    for name in names:
        part, k = _safe(name), 1
        while (part if k == 1 else f"{part}-{k}").lower() in taken:
            k += 1
        part = part if k == 1 else f"{part}-{k}"
        taken.add(part.lower())
        parts[name] = part
    return parts


def _save_npy(tmp, array):
    import numpy as np

    with open(tmp, "wb") as handle:
        np.save(handle, array)


def _save_csv(tmp, columns):
    import numpy as np

    positions, values = columns["positions"], columns["values"]
    n = len(positions)
    table = np.column_stack([np.arange(n)] + [positions] + [values[k] for k in values]) if n else \
        np.empty((0, 4 + len(values)))
    header = ",".join(["vertex", "x", "y", "z", *values])
    np.savetxt(tmp, table, delimiter=",", header=header, comments="",
               fmt=["%d"] + ["%.9g"] * (3 + len(values)))


def _check_ply(tmp, objects):
    """Blender's PLY exporter must have written every value attribute as a vertex property."""
    with open(tmp, "rb") as handle:
        head = handle.read(8192).split(b"end_header")[0].decode("ascii", "replace")
    wanted = {name for o in objects for name in VALUE_ATTRIBUTES if _is_point_float(o.data, name)}
    written = {line.split()[-1] for line in head.splitlines() if line.startswith("property ")}
    missing = sorted(wanted - written)
    if missing:
        raise BatchError(f"Blender's PLY exporter did not write {', '.join(missing)}")


def _mesh_counts(bpy, objects, evaluated=False):
    """(vertices, faces, face corners) the exporters write for ``objects``: their evaluated meshes'
    with ``evaluated`` (modifiers applied), else their own."""
    vertices = faces = corners = 0
    depsgraph = bpy.context.evaluated_depsgraph_get() if evaluated else None
    for obj in objects:
        mesh = obj.evaluated_get(depsgraph).data if evaluated else obj.data
        vertices, faces, corners = vertices + len(mesh.vertices), faces + len(mesh.polygons), corners + len(mesh.loops)
    return vertices, faces, corners


def _check_complete(fmt, tmp, counts):
    """``BatchError`` unless the PLY or OBJ file ``tmp`` is whole: Blender's exporters do not
    report a short write (a full disk left a truncated PLY, an empty OBJ, and the run exited 0).

    A PLY's size must be what its header makes it (a binary one: each element's count times its
    record size; the faces' lists from ``counts``, the exported meshes' (vertices, faces, face
    corners), else at least three corners each; an ASCII one: a line per element); an OBJ must
    hold a ``v`` line per vertex and an ``f`` line per face of ``counts``, and end its last line.
    Counts bytes, not numbers (0.01 s at a million vertices)."""
    with open(tmp, "rb") as handle:
        problem = (_ply_short if fmt == "ply" else _obj_short)(handle, counts)
    if problem:
        raise BatchError(f"cannot write {tmp}: Blender's {fmt.upper()} exporter wrote {problem} "
                         "(disk full?)")


def _count_in(handle, patterns, start=b"\n"):
    """How often each of ``patterns`` (non-empty bytes) occurs in the rest of the file (read in
    16 MB pieces), ``start`` put before it (a line start: ``b"\\nv "`` counts the first line too)."""
    found, tail = [0] * len(patterns), start
    keep = max(len(p) for p in patterns) - 1  # (enough to finish any pattern the piece cut)
    for chunk in iter(lambda: handle.read(1 << 24), b""):
        piece = tail + chunk
        for k, pattern in enumerate(patterns):
            # Those wholly in the carried tail were counted with the piece before (or are start's).
            found[k] += piece.count(pattern) - tail.count(pattern)
        tail = piece[len(piece) - keep:] if keep else b""  # (piece[-0:] would be all of it)
    return found


def _ply_short(handle, counts):
    """What a PLY file lacks (see :func:`_check_complete`), or None when it is whole."""
    size = os.fstat(handle.fileno()).st_size
    head = handle.read(1 << 16)
    end = head.find(b"end_header\n")
    if not head.startswith(b"ply\n") or end < 0:
        return f"{size:,} bytes and no whole header"
    body = end + len(b"end_header\n")
    fmt, elements = None, []  # [name, count, fixed record size, [(count size, index size)] of its lists]
    for line in head[:end].decode("ascii", "replace").splitlines():
        words = line.split()
        if words[:1] == ["format"] and len(words) > 1:
            fmt = words[1]
        elif words[:1] == ["element"] and len(words) == 3:
            elements.append([words[1], int(words[2]), 0, []])
        elif words[:1] == ["property"] and elements and len(words) >= 3:
            sizes = [int(_PLY_TYPES.get(kind, "i0")[1:]) for kind in words[1:-1] if kind != "list"]
            if words[1] == "list" and len(sizes) == 2:
                elements[-1][3].append(tuple(sizes))
            elif sizes:
                elements[-1][2] += sizes[0]
    total = sum(count for _, count, _, _ in elements)
    if fmt == "ascii":
        handle.seek(body)
        [lines] = _count_in(handle, [b"\n"], b"")
        handle.seek(max(size - 1, 0))
        if lines < total or (total and handle.read(1) != b"\n"):
            return f"{min(lines, total):,} of its {total:,} element lines"
        return None
    expected = body
    _, faces, corners = counts
    for name, count, fixed, lists in elements:
        expected += count * fixed
        for count_size, index_size in lists:
            if name == "face" and count == faces:  # (each polygon as it is: export_triangulated_mesh=False)
                expected += count * count_size + corners * index_size
            else:
                expected += count * (count_size + 3 * index_size)  # (at least a triangle each)
    if size < expected:
        return f"{size:,} of its {expected:,} bytes"
    return None


def _obj_short(handle, counts):
    """What an OBJ file lacks (see :func:`_check_complete`), or None when it is whole."""
    vertices, faces, _ = counts
    size = os.fstat(handle.fileno()).st_size
    found_v, found_f = _count_in(handle, [b"\nv ", b"\nf "])
    handle.seek(max(size - 1, 0))
    if found_v < vertices or found_f < faces or not size or handle.read(1) != b"\n":
        return f"{size:,} bytes: {found_v:,} of its {vertices:,} vertices, {found_f:,} of its {faces:,} faces"
    return None
