"""The --step syntax: converters for each operator's parameters (:data:`STEPS`), :class:`Step`,
:func:`parse_step`, and :func:`resolve_steps`, which checks what the table does not know
against the operator's own RNA once Blender is loaded."""

from .common import CURVATURE_ATTRIBUTES, EXIT_USAGE, PRINCIPAL_ATTRIBUTES, BatchError

#: Steps that only measure: they leave the vertices (and so earlier values) in place.
MEASURING_STEPS = ("curvature", "principal")


def _enum(*choices, aliases=None):
    table = {c.lower(): c for c in choices}
    table.update(aliases or {})

    def convert(text):
        key = text.strip().lower().replace("-", "_")
        if key not in table:
            raise ValueError(f"one of {', '.join(c.lower() for c in choices)}")
        return table[key]

    convert.choices = table
    return convert


def _number(kind, low=None, high=None):
    def convert(text):
        try:
            value = kind(text)
        except ValueError:
            raise ValueError("an integer" if kind is int else "a number") from None
        if value != value or (low is not None and value < low) or (high is not None and value > high):
            raise ValueError(f"a number from {low} to {high}" if high is not None else f"at least {low}")
        return value

    return convert


def _bool(text):
    key = text.strip().lower()
    if key in ("1", "true", "yes", "on"):
        return True
    if key in ("0", "false", "no", "off"):
        return False
    raise ValueError("0 or 1")


def _name(text):
    text = text.strip()
    if not text:
        raise ValueError("a name")
    return text


def _label(text):
    text = text.strip()
    if not text or not all(c.isalnum() or c in "-_" for c in text):
        raise ValueError("letters, digits, '-' or '_'")
    return text


_KIND = _enum("UNIFORM_MEAN", "MEAN", "GAUSSIAN", aliases={
    "uniform": "UNIFORM_MEAN", "laplace_beltrami": "MEAN", "lb": "MEAN", "cotan": "MEAN"})
_METHOD = _enum("UNIFORM", "COTAN", aliases={"laplace_beltrami": "COTAN", "lb": "COTAN"})
_SMOOTH_METHOD = _enum("UNIFORM", "COTAN", "TAUBIN", "IMPLICIT",
                       aliases={"laplace_beltrami": "COTAN", "lb": "COTAN"})
_AREA = _enum("BARYCENTRIC", "VORONOI", aliases={"mixed": "VORONOI"})
_DISPLAY = _enum(*PRINCIPAL_ATTRIBUTES, aliases={
    "max": "principal_curvature_max", "k1": "principal_curvature_max",
    "min": "principal_curvature_min", "k2": "principal_curvature_min"})
_ITERATIONS = _number(int, 0, 100000)
_STEP = _number(float, 0.0, 1.0)
_ALPHA = _number(float, 0.0, 1000.0)
_COLOUR_RANGE = {
    "range_mode": _enum("PERCENTILE", "MANUAL"),
    "percentile": _number(float, 0.0, 49.0),
    "range_min": _number(float),
    "range_max": _number(float),
    "use_evaluated": _bool,
}
_VERTEX_GROUP = {"vertex_group": _name, "invert_vertex_group": _bool}

#: step name -> (operator name in bpy.ops.mesh, key of a bare value, {parameter: converter}).
#: The table knows the operators' options at the time of writing (with aliases); anything else
#: is looked up in the operator's RNA when Blender is loaded (:func:`resolve_steps`), so a new
#: enum item (e.g. a smoothing method) or property works as key=value without changing this table.
STEPS = {
    "curvature": ("lapis_curvature", "kind", {"kind": _KIND, "area": _AREA, "signed": _bool, **_COLOUR_RANGE}),
    "principal": ("lapis_principal_curvatures", "display", {"display": _DISPLAY, "area": _AREA,
                                                             **_COLOUR_RANGE}),
    "smooth": ("lapis_smooth", "method", {
        "method": _SMOOTH_METHOD, "iterations": _ITERATIONS, "step": _STEP, "clamp_weights": _bool,
        "taubin_laplacian": _METHOD, "pass_band": _number(float, 0.001, 0.99),
        "time_step": _number(float, 1e-6, 1e6), "preserve_volume": _bool, **_VERTEX_GROUP}),
    "enhance": ("lapis_enhance", "method", {
        "method": _METHOD, "iterations": _ITERATIONS, "alpha": _ALPHA, "step": _STEP, "clamp_weights": _bool,
        **_VERTEX_GROUP}),
    "enhance_repair": ("lapis_enhance_repair", "method", {
        "rounds": _number(int, 1, 100), "method": _METHOD, "iterations": _ITERATIONS, "alpha": _ALPHA,
        "step": _STEP, "clamp_weights": _bool, "repair_iterations": _number(int, 0, 1000),
        "max_extra_repair": _number(int, 0, 1000), **_VERTEX_GROUP}),
    # Not operators: bookkeeping steps of the pipeline itself.
    "save": (None, "label", {"label": _label}),
    "reload": (None, None, {}),
}
STEP_ALIASES = {"repair": "enhance_repair", "enhance_and_repair": "enhance_repair",
                "principal_curvatures": "principal"}
#: Defaults shown in progress lines (the operators' own defaults, SPEC §1).
STEP_DEFAULTS = {
    "curvature": {"kind": "MEAN", "area": "BARYCENTRIC"},
    "principal": {"display": "shape_index", "area": "VORONOI"},
    "smooth": {"method": "UNIFORM", "iterations": 10, "step": 0.5},
    "enhance": {"method": "COTAN", "iterations": 10, "alpha": 2.0},
    "enhance_repair": {"rounds": 2, "method": "COTAN", "iterations": 10, "alpha": 2.0, "repair_iterations": 3},
    "save": {},
    "reload": {},
}


class Step:
    """One pipeline step: an operator and the properties it is called with.

    ``deferred`` holds ``{key: text}`` the static table does not know (a new property or enum
    item of the operator, or a typo): :func:`resolve_steps` converts them from the operator's RNA.
    """

    def __init__(self, name, params, deferred=None):
        self.name = name
        self.operator = STEPS[name][0]
        self.params = params
        self.deferred = dict(deferred or {})

    @property
    def measures(self):
        """True for steps that leave the vertices where they are."""
        return self.name in MEASURING_STEPS

    def value_attribute(self):
        """The attribute a measuring step shows in its color map."""
        if self.name == "curvature":
            return CURVATURE_ATTRIBUTES.get(self.params.get("kind", "MEAN"))
        if self.name == "principal":
            return self.params.get("display", "shape_index")
        return None

    def describe(self):
        shown = dict(STEP_DEFAULTS[self.name], **self.params)
        if self.name == "curvature" and shown["kind"] == "UNIFORM_MEAN":
            shown.pop("area")
        shown.update(self.deferred)
        return " ".join([self.name] + [f"{k}={_show(v)}" for k, v in shown.items()])

    def to_json(self):
        if self.deferred:
            raise AssertionError("resolve the step's parameters first")
        return {"name": self.name, "params": self.params}

    @classmethod
    def from_json(cls, data):
        return cls(data["name"], data["params"])

    def __repr__(self):
        return f"Step({self.name!r}, {self.params!r})" + (f" deferred {self.deferred!r}" if self.deferred else "")


def _show(value):
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def parse_step(text):
    """``"smooth:uniform,iterations=3"`` -> ``Step('smooth', {'method': 'UNIFORM', 'iterations': 3})``.

    Raises ValueError with a message for the user. Keys and enum values of an operator step that
    the static table does not know are kept in ``step.deferred`` for :func:`resolve_steps`.
    """
    # The name ends at the first ':' or ',': "enhance,alpha=2" is "enhance" with no METHOD, as the help writes it.
    text = text.strip()
    end = min((i for i in (text.find(":"), text.find(",")) if i >= 0), default=len(text))
    name, rest = text[:end], text[end + 1:]
    name = name.strip().lower().replace("-", "_")
    name = STEP_ALIASES.get(name, name)
    if name not in STEPS:
        raise ValueError(f"unknown step '{name}' (steps: {', '.join(STEPS)}; also "
                         f"{', '.join(STEP_ALIASES)})")
    operator, bare_key, spec = STEPS[name]
    params, deferred = {}, {}
    for item in filter(None, (part.strip() for part in rest.split(","))):
        key, eq, value = item.partition("=")
        key = key.strip().lower().replace("-", "_")
        if not eq and bare_key:
            key, value = bare_key, item
        if key in params or key in deferred:
            raise ValueError(f"parameter '{key}' given twice in '{text}'")
        if key not in spec:
            if operator is None:
                raise ValueError(f"unknown parameter '{key}' for step '{name}' "
                                 f"(parameters: {', '.join(spec) or 'none'})")
            deferred[key] = value.strip()
            continue
        convert = spec[key]
        if hasattr(convert, "choices") and value.strip().lower().replace("-", "_") not in convert.choices:
            deferred[key] = value.strip()  # perhaps an enum item added to the operator since
            continue
        try:
            params[key] = convert(value)
        except ValueError as error:
            raise ValueError(f"{name}: {key}={value.strip()!r} should be {error}") from None
    # (the operator would swap a reversed range, and ignore signed for other kinds, without a word)
    reversed_range = _reversed_range(name, params, RANGE_DEFAULTS)
    if reversed_range:
        raise ValueError(reversed_range)
    if name == "curvature" and params.get("signed") and params.get("kind", "MEAN") != "MEAN":
        raise ValueError(f"{name}: signed=1 is for kind=mean only (the Laplace-Beltrami mean curvature), "
                         f"not kind={params['kind'].lower()}")
    if name == "save" and "label" not in params:
        raise ValueError("save needs a label, e.g. save:smoothed (it names the files <input>.<label>.*)")
    return Step(name, params, deferred)


#: The operators' color range defaults (properties.range_min_property, range_max_property), for
#: a range given by one end only; :func:`resolve_steps` checks again with the operator's RNA.
RANGE_DEFAULTS = {"range_min": 0.0, "range_max": 1.0}


def _reversed_range(name, params, defaults):
    """The message for a color range whose low end is above its high end, or None. An end not
    given is the operator's default: range_min=5 alone is 5 to 1."""
    if "range_min" not in params and "range_max" not in params:
        return None
    low = params.get("range_min", defaults["range_min"])
    high = params.get("range_max", defaults["range_max"])
    if low <= high:
        return None
    shown = {key: _show(params[key]) if key in params else f"{_show(defaults[key])} (the default)"
             for key in ("range_min", "range_max")}
    return f"{name}: range_min={shown['range_min']} is above range_max={shown['range_max']}"


def _one_ended_range(step):
    """True for an operator step given one end of its color range: the other is the operator's."""
    return bool(step.operator) and ("range_min" in step.params) != ("range_max" in step.params)


def operator_properties(bpy, operator):
    """``{identifier: bpy.types.Property}`` of ``bpy.ops.mesh.<operator>``."""
    rna = getattr(bpy.ops.mesh, operator).get_rna_type()
    return {p.identifier: p for p in rna.properties if p.identifier != "rna_type"}


def rna_converter(prop):
    """A converter like the static table's, from an operator property's RNA (type, items, hard range)."""
    if getattr(prop, "is_array", False) or getattr(prop, "array_length", 0):
        return None
    if prop.type == "ENUM":
        if prop.is_enum_flag:
            return None
        return _enum(*(item.identifier for item in prop.enum_items))
    if prop.type == "BOOLEAN":
        return _bool
    if prop.type in ("INT", "FLOAT"):
        kind = int if prop.type == "INT" else float
        low = prop.hard_min if abs(prop.hard_min) < 1e30 else None
        high = prop.hard_max if abs(prop.hard_max) < 1e30 else None
        return _number(kind, low, high)
    if prop.type == "STRING":
        return lambda text: text.strip()
    return None


def resolve_steps(steps, bpy):
    """Convert every step's ``deferred`` parameters with the operator's own RNA.

    Raises BatchError(code=2) for parameters or values the operator does not have either.
    """
    for step in steps:
        if _one_ended_range(step):
            props = operator_properties(bpy, step.operator)
            defaults = {key: props[key].default if key in props else value
                        for key, value in RANGE_DEFAULTS.items()}
            reversed_range = _reversed_range(step.name, step.params, defaults)
            if reversed_range:
                raise BatchError(f"--step: {reversed_range} (see --help)", EXIT_USAGE)
        if not step.deferred:
            continue
        props = operator_properties(bpy, step.operator)
        spec = STEPS[step.name][2]
        for key, text in list(step.deferred.items()):
            convert = rna_converter(props[key]) if key in props else None
            if convert is None:
                known = list(spec) + [k for k, p in props.items() if k not in spec and rna_converter(p)]
                raise BatchError(f"--step: unknown parameter '{key}' for step '{step.name}' "
                                 f"(parameters: {', '.join(known)}) (see --help)", EXIT_USAGE)
            static = spec.get(key)
            try:
                value = convert(text)
            except ValueError as error:
                message = str(error)
                if hasattr(convert, "choices"):  # the operator's items, and the table's aliases
                    extra = [a for a in getattr(static, "choices", {}) if a not in convert.choices]
                    message = "one of " + ", ".join(list(convert.choices) + extra)
                raise BatchError(f"--step: {step.name}: {key}={text!r} should be {message} (see --help)",
                                 EXIT_USAGE) from None
            step.params[key] = value
            del step.deferred[key]
    return steps
