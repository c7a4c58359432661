"""The inputs of a run: command-line files, folders and glob patterns expanded into
:class:`Input`, what can be wrong with each before Blender reads it, and the scan of OBJ, PLY
and STL files for NaN and infinite coordinates (which Blender's importers would read as 0)."""

import glob
import os
import re

from .common import INPUT_FORMATS, BatchError


class Input:
    """One mesh file to process: ``path`` as found, ``subdir`` its folder under --out, and
    ``problem``, the reason it cannot be processed (missing, unsupported, ...), or None."""

    __slots__ = ("path", "subdir", "problem")

    def __init__(self, path, subdir="", problem=None):
        self.path, self.subdir, self.problem = path, subdir, problem

    def __repr__(self):
        return f"Input({self.path!r}, {self.subdir!r}, {self.problem!r})"

    def __eq__(self, other):
        return isinstance(other, Input) and (self.path, self.subdir, self.problem) == \
            (other.path, other.subdir, other.problem)


def _is_mesh_file(path):
    return os.path.splitext(path)[1].lower() in INPUT_FORMATS and os.path.isfile(path)


def _folder_meshes(folder, recursive, skip=None, skipped=None):
    """Mesh files in ``folder`` (and its subfolders), sorted, hidden files and folders skipped,
    and those ``skip(path)`` is true for (added to the list ``skipped``)."""
    found = []
    for root, dirs, files in os.walk(folder):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for path in (os.path.join(root, f) for f in sorted(files) if not f.startswith(".")):
            if not _is_mesh_file(path):
                continue
            if skip is not None and skip(path):
                if skipped is not None:
                    skipped.append(path)
                continue
            found.append(path)
        if not recursive:
            break
    return found


def _is_below(path, folder):
    """True when the real path ``path`` is inside the real path ``folder`` (not ``folder`` itself)."""
    try:
        return path != folder and os.path.commonpath([path, folder]) == folder
    except ValueError:  # another drive (Windows)
        return False


def _output_folder_test(root, out_dir):
    """For a folder or glob pattern expanded from ``root``: a test true for the files inside the
    output folder when it is below ``root`` (``lapis_batch.py . -r`` and the default ./out): those
    are an earlier run's outputs, which a second run would read back as inputs (writing
    out/out/...). None when the output folder is ``root`` itself or elsewhere: writing beside the
    inputs is a choice, their files stay inputs, and an output that would overwrite one of them is
    refused (:func:`cli.planned_mesh_outputs`)."""
    if out_dir is None:
        return None
    out, root = os.path.realpath(out_dir), os.path.realpath(root)
    if not _is_below(out, root):
        return None
    return lambda path: _is_below(os.path.realpath(path), out)


def _has_magic(text):
    return any(c in text for c in "*?[")


def _glob_base(pattern):
    """The leading folders of ``pattern`` without wildcards: 'scans/*/x.obj' -> 'scans'."""
    parts = pattern.replace(os.sep, "/").split("/")
    fixed = []
    for part in parts[:-1]:
        if _has_magic(part):
            break
        fixed.append(part)
    return "/".join(fixed) + ("/" if fixed == [""] else "") or "."


def _subdir(path, base):
    rel = os.path.dirname(os.path.relpath(path, base))
    return "" if rel in ("", ".") or rel.startswith("..") else rel


def expand_inputs(items, recursive=False, out_dir=None, skipped=None):
    """Command-line inputs -> [:class:`Input`]: files as given, folders and glob patterns expanded
    (the script's own expansion: no shell needed). Every problem it can see without Blender
    (missing, not a file, unsupported format, unreadable, no match, no mesh file) is recorded
    in ``Input.problem``; duplicates (the same file twice) are dropped. Folders and patterns
    leave out the files inside the output folder ``out_dir`` when it is below them (see
    :func:`_output_folder_test`); those go to the list ``skipped``."""
    expanded = []
    skipped = [] if skipped is None else skipped
    for item in items:
        if os.path.isdir(item):
            in_output = _output_folder_test(item, out_dir)
            before = len(skipped)
            found = _folder_meshes(item, recursive, in_output, skipped)
            if not found:
                hint = ""
                if len(skipped) > before:
                    hint = (f"; {len(skipped) - before} in the output folder {out_dir} were left out "
                            "(an earlier run's outputs): name them to read them")
                elif not recursive and _folder_meshes(item, True, in_output):
                    hint = "; its subfolders have some: add --recursive"
                expanded.append(Input(item, "", f"{item}: no mesh files ({' '.join(INPUT_FORMATS)}) in the "
                                                f"folder{' or its subfolders' if recursive else ''}{hint}"))
            expanded += [Input(path, _subdir(path, item)) for path in found]
        elif _has_magic(item) and not os.path.exists(item):
            matches = sorted(glob.glob(item, recursive=True))
            base = _glob_base(item)
            in_output = _output_folder_test(base, out_dir)
            before = len(skipped)
            found = []
            for match in matches:
                if os.path.isdir(match):
                    found += _folder_meshes(match, recursive, in_output, skipped)
                elif _is_mesh_file(match) and not os.path.basename(match).startswith("."):
                    if in_output is not None and in_output(match):
                        skipped.append(match)
                    else:
                        found.append(match)
            if not found:
                if len(skipped) > before:
                    others = (f" except {len(skipped) - before} in the output folder {out_dir} (an earlier run's "
                              "outputs): name them to read them")
                else:
                    others = f" ({len(matches)} other file{'s' if len(matches) != 1 else ''} do)" if matches else ""
                expanded.append(Input(item, "", f"{item}: no mesh file matches{others}"))
            expanded += [Input(path, _subdir(path, base)) for path in found]
        else:
            expanded.append(Input(item, "", _file_problem(item)))
    unique, seen = [], set()
    for inp in expanded:
        key = os.path.realpath(inp.path) if inp.problem is None else ("problem", inp.path, inp.problem)
        if key not in seen:
            seen.add(key)
            unique.append(inp)
    return unique


def _file_problem(path):
    """Why an explicitly named file cannot be an input, or None."""
    ext = os.path.splitext(path)[1].lower()
    if not os.path.exists(path):
        return f"{path}: no such file"
    if not os.path.isfile(path):
        return f"{path}: not a file"
    if ext not in INPUT_FORMATS:
        return f"{path}: unsupported format '{ext}' (use {', '.join(INPUT_FORMATS)})"
    try:
        with open(path, "rb") as handle:
            handle.read(1)
    except OSError as error:
        return f"{path}: cannot read: {error.strerror or error}"
    return None


def check_inputs(inputs):
    """All or nothing: fail before any work when an input is missing, not a file, unreadable,
    of an unknown format, or a folder or pattern without mesh files."""
    for inp in inputs:
        if inp.problem:
            raise BatchError(inp.problem)


# --------------------------------------------------------------------------- NaN and infinity in mesh files

#: Bytes one of which every non-finite number's text has: each spelling of NaN and infinity
#: ("nan", "inf", "Infinity", any case) an n, a value too large for float32 (1e39) an exponent.
_SUSPECT_BYTES = (b"n", b"N", b"e", b"E")
_SUSPECT = re.compile(rb"[nNeE]")
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def nonfinite_vertices(path, found=None):
    """How many vertices of the OBJ, PLY or STL file ``path`` have a NaN or infinite coordinate
    (or one too large for Blender's float32), or None when this reader cannot tell (a layout it
    does not know: the file is then imported unchecked, as before).

    Blender's importers read such coordinates as 0 (5.3 moves the whole vertex to the origin,
    4.2 zeroes the component), and the operators would then measure the corrupted mesh without
    a word; a .blend keeps them, and the operators refuse them. Reads only the coordinates,
    with numpy; at a million vertices (2 million triangles) on the test machine: binary PLY
    0.02 s, binary STL 0.15 s, ASCII PLY 0.15 s, OBJ 0.25 s (0.65 s written with exponents),
    ASCII STL (300 MB) 1.4 s, against 0.6-3 s for Blender's import. Text is parsed only where a
    number could be non-finite. ``found`` (a dict), for an OBJ: gets ``vertices``, the number of
    its vertex lines (Blender's importer drops the vertices no face or edge uses).
    """
    ext = os.path.splitext(path)[1].lower()
    reader = {".obj": _obj_nonfinite, ".ply": _ply_nonfinite, ".stl": _stl_nonfinite}.get(ext)
    if reader is None:
        return None
    try:
        with open(path, "rb") as handle:
            return reader(handle, found) if ext == ".obj" else reader(handle)
    except (OSError, ValueError, DeprecationWarning):  # unreadable or malformed: the importer says so
        return None


def _count_nonfinite(xyz, distinct=False):
    """Rows of ``xyz`` (n x 3) with a coordinate that is not finite in float32; ``distinct``:
    count equal rows once (STL repeats a vertex in each of its triangles, Blender welds them)."""
    import numpy as np

    with np.errstate(over="ignore"):  # a float64 1e39 is inf in float32, as Blender reads it
        xyz = np.ascontiguousarray(xyz, dtype=np.float32)
    bad = xyz[~np.isfinite(xyz).all(axis=1)]
    if distinct and len(bad):
        return len(np.unique(bad.view(np.dtype((np.void, bad.itemsize * 3)))))
    return len(bad)


def _text_nonfinite(rows, distinct=False):
    """:func:`_count_nonfinite` of texts "x y z ..." (one per vertex); only the rows that could
    hold a non-finite number (:data:`_SUSPECT`) are parsed, usually none."""
    import numpy as np

    joined = b"\n".join(rows)
    if not any(byte in joined for byte in _SUSPECT_BYTES):
        return 0
    if joined.count(b"e") + joined.count(b"E") > len(rows):  # written with exponents ("%e"): parse all
        values = _numbers(joined)  # at once, in the usual case of exactly x, y, z on each row
        if values is not None and values.size == 3 * len(rows):
            return _count_nonfinite(values.reshape(-1, 3), distinct)
    suspects = [row.split()[:3] for row in rows if _SUSPECT.search(row)]
    if not suspects:
        return 0
    xyz = np.array(suspects, dtype=bytes)  # (a row of fewer numbers: ValueError, "cannot tell")
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError("not three coordinates per vertex")
    return _count_nonfinite(xyz.astype(np.float64), distinct)


def _mapped(handle):
    """The file as a read-only buffer (no copy in memory), or b"" when it is empty."""
    import mmap

    if os.fstat(handle.fileno()).st_size == 0:
        return b""
    return mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ)


#: What Blender's OBJ importer takes for a space, before a line's keyword and after it: any byte up
#: to the space but the newline (an indented line is read, "o\r" of a CRLF file starts an object).
_OBJ_BLANK = rb"[\x00-\x09\x0b-\x20]"


def _obj_nonfinite(handle, found=None):
    """OBJ: the "v x y z [w]" lines (not vn, vt, vp), indented too; their number goes into ``found``."""
    data = _mapped(handle)
    # A pattern that starts with a literal newline is searched fast; the first line on its own.
    rows = re.findall(rb"\n" + _OBJ_BLANK + rb"*v" + _OBJ_BLANK + rb"([^\n]*)", data)
    first = re.match(_OBJ_BLANK + rb"*v" + _OBJ_BLANK + rb"([^\n]*)", data)
    rows = ([first.group(1)] if first else []) + rows
    if found is not None:
        found["vertices"] = len(rows)
    return _text_nonfinite(rows)


def obj_vertex_uses(path):
    """``(by object, in all)``: how many vertices the faces and polylines of each object of the
    OBJ file ``path`` use, summed over its objects, and how many they use in all; None when this
    reader cannot tell.

    OBJ numbers its vertices across the file, and Blender's importer gives each object (``o``)
    a copy of those its own faces and polylines use and drops the rest: what it drops is the
    file's vertices less those used in all, and objects that share vertices import more than
    that (the first number is what Blender imports, which tells that this reader read the file
    as it did). As the importer, it counts the corners of an ``f`` or ``l`` line up to the first
    that is not a vertex read yet (a forward number, one out of range: that face or polyline is
    dropped, with a warning); lines continued with a backslash are joined, indented ones read, and
    an ``o`` and a blank with no name after it start an object (``o`` alone on its line is no
    object line: the importer warns and goes on, :data:`_OBJ_BLANK`). A line it cannot read
    (a comment after the corners) makes it say None. At a million vertices in two objects (2
    million triangles, 74 MB) 3 s on the test machine, against 2.2 s for Blender's import: it
    is read only for an OBJ of several objects."""
    try:
        with open(path, "rb") as handle:
            return _obj_vertex_uses(_mapped(handle))
    except (OSError, ValueError):  # (gone or changed since the import: it cannot tell)
        return None


def _obj_vertex_uses(data):
    import numpy as np

    if b"\\" in data:
        data = re.sub(rb"\\\r?\n", b" ", data)
    if re.match(_OBJ_BLANK, data) or re.search(rb"\n" + _OBJ_BLANK, data):  # (indented lines: as the importer)
        data = re.sub(rb"(?m)^" + _OBJ_BLANK + rb"+", b"", data)
    raw = np.frombuffer(data, np.uint8)
    starts = np.concatenate(([0], np.flatnonzero(raw == ord("\n")) + 1))
    starts = starts[starts + 1 < len(raw)]
    # (a keyword is one letter and a blank: "o" alone on its line is no object, "o " one without a name)
    keyword = np.where((raw[starts + 1] <= ord(" ")) & (raw[starts + 1] != ord("\n")), raw[starts], 0)
    is_vertex = keyword == ord("v")
    lines = np.flatnonzero((keyword == ord("f")) | (keyword == ord("l")))
    read = (np.cumsum(is_vertex) - is_vertex)[lines]  # (the vertices before each face or polyline)
    objects = np.cumsum(keyword == ord("o"))[lines]
    rows = re.findall(rb"(?m)^[fl]" + _OBJ_BLANK + rb"([^\n]*)", data)
    if len(rows) != len(lines):
        return None
    numbers, apart = _corners(rows)
    if numbers is None:
        return None
    row = np.cumsum(apart)[~apart]
    numbers = numbers[~apart]
    read, objects = read[row], objects[row]
    index = np.where(numbers > 0, numbers - 1, read + numbers)  # (a negative number counts back)
    bad = (index < 0) | (index >= read)
    if bad.any():  # (a line's corners up to its first bad one: no more bad ones before them than before the line)
        bad_before = np.cumsum(bad) - bad
        first = np.flatnonzero(np.concatenate(([True], row[1:] != row[:-1])))
        used = ~bad & (bad_before == np.repeat(bad_before[first], np.diff(np.append(first, len(row)))))
        index, objects = index[used], objects[used]
    ends = np.append(np.flatnonzero(objects[1:] != objects[:-1]) + 1, len(index))  # (objects come in turn)
    return sum(_distinct(index[start:end]) for start, end in zip(np.append(0, ends[:-1]), ends)), _distinct(index)


def _corners(rows):
    """``(numbers, apart)``: the vertex numbers of the corners of ``rows``, the texts of OBJ faces
    or polylines (of ``v/vt/vn`` the first), as int64 with an element between two rows, which
    ``apart`` marks; (None, None) if one does not parse."""
    import warnings

    import numpy as np

    numbers = None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", DeprecationWarning)  # numpy 1.x: text it could not read
            # (as integers: twice as fast as floats; 0 is no vertex number, so it can part the rows)
            numbers = np.fromstring(re.sub(rb"/\S*", b"", b" 0 ".join(rows)), sep=" ", dtype=np.int64)
    except (ValueError, DeprecationWarning):
        pass
    if numbers is not None and np.count_nonzero(numbers == 0) == max(len(rows) - 1, 0):
        return numbers, numbers == 0
    # A corner 0 (a file may have one all the same: its face is dropped), or a number that is no
    # integer: read as floats, the rows apart by a NaN.
    values = _numbers(re.sub(rb"/\S*", b"", b" nan ".join(rows)))
    if values is None:
        return None, None
    apart = np.isnan(values)
    if not np.array_equal(values[~apart], np.round(values[~apart])):
        return None, None
    return np.nan_to_num(np.clip(values, -2.0 ** 62, 2.0 ** 62)).astype(np.int64), apart


def _distinct(numbers):
    """How many different numbers (not negative) ``numbers`` holds: marked in an array as long as
    their range, when that is not much longer than they are (an object's vertices are usually
    together in the file), else sorted."""
    import numpy as np

    if not len(numbers):
        return 0
    low, high = int(numbers.min()), int(numbers.max())
    if high - low > 8 * len(numbers) + 4096:
        return len(np.unique(numbers))
    seen = np.zeros(high - low + 1, dtype=bool)
    seen[numbers - low] = True
    return int(np.count_nonzero(seen))


def _ply_nonfinite(handle):
    """PLY, ASCII or binary: the x, y, z properties of the vertex element. Binary files only when
    the elements before it (if any) have no list properties, whose size is not known in advance."""
    import numpy as np

    if handle.readline().strip() != b"ply":
        return None
    fmt, elements = None, []  # elements: [name, count, [(property, numpy type or None for a list)]]
    for line in iter(handle.readline, b""):
        words = line.decode("ascii", "replace").split()
        if words[:1] == ["format"] and len(words) > 1:
            fmt = words[1]
        elif words[:1] == ["element"] and len(words) == 3:
            elements.append((words[1], int(words[2]), []))
        elif words[:1] == ["property"] and elements and len(words) >= 3:
            elements[-1][2].append((words[-1], None if words[1] == "list" else _PLY_TYPES.get(words[1])))
        elif words[:1] == ["end_header"]:
            break
    else:
        return None
    names = [element[0] for element in elements]
    if "vertex" not in names:
        return None
    k = names.index("vertex")
    count, properties = elements[k][1], elements[k][2]
    columns = [name for name, _ in properties]
    if any(kind is None for _, kind in properties) or not {"x", "y", "z"} <= set(columns):
        return None
    if fmt == "ascii":  # one line per element: skip those of the elements before the vertices
        return _ply_ascii_nonfinite(handle.read(), sum(element[1] for element in elements[:k]), count, columns)
    endian = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
    before = [kind for element in elements[:k] for _, kind in element[2]]
    if endian is None or None in before:
        return None
    handle.seek(sum(element[1] * np.dtype([(f"p{i}", kind) for i, (_, kind) in enumerate(element[2])]).itemsize
                    for element in elements[:k]), os.SEEK_CUR)
    table = np.fromfile(handle, dtype=np.dtype([(name, endian + kind) for name, kind in properties]), count=count)
    if len(table) < count:
        return None
    return _count_nonfinite(np.column_stack([table["x"], table["y"], table["z"]]))


def _numbers(text):
    """The whitespace-separated numbers of ``text`` as float64, or None if one does not parse."""
    import warnings

    import numpy as np

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", DeprecationWarning)  # numpy 1.x: text it could not read
            return np.fromstring(text, sep=" ")
    except (ValueError, DeprecationWarning):
        return None


def _ply_ascii_nonfinite(data, skip, count, columns):
    import numpy as np

    ends = np.flatnonzero(np.frombuffer(data, np.uint8) == ord("\n"))
    if not data.endswith(b"\n"):
        ends = np.append(ends, len(data))
    if len(ends) < skip + count or count == 0:
        return None if count else 0
    block = data[ends[skip - 1] + 1 if skip else 0:ends[skip + count - 1]]
    if not any(byte in block for byte in _SUSPECT_BYTES):
        return 0
    values = _numbers(block)
    if values is None or values.size != count * len(columns):
        return None
    table = values.reshape(count, len(columns))
    return _count_nonfinite(table[:, [columns.index(axis) for axis in ("x", "y", "z")]])


def _stl_nonfinite(handle):
    """STL, binary (80-byte header, triangle count, 50-byte triangles) or ASCII ("vertex x y z")."""
    import numpy as np

    head = handle.read(84)
    size = os.fstat(handle.fileno()).st_size
    if len(head) == 84 and 84 + 50 * int.from_bytes(head[80:84], "little") == size:  # binary, even if it
        # starts with "solid" as some exporters' headers do
        record = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attributes", "<u2")])
        triangles = np.fromfile(handle, dtype=record)
        return _count_nonfinite(triangles["corners"].reshape(-1, 3), distinct=True)
    if not head.lstrip().lower().startswith(b"solid"):
        return None
    return _text_nonfinite(re.findall(rb"vertex[ \t]+([^\n]*)", _mapped(handle)), distinct=True)
