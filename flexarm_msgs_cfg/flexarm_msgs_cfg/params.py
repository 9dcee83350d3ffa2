"""Validated reading of the project's YAML parameter files.

Every file (robot description, gains, scenarios) goes through these helpers once, at start-up, so an
invalid file is refused with the file, the key path and the offending value in one line, and nothing
downstream re-parses a file. What the schema enforces:

* a custom PyYAML loader (`load_yaml`): a key given twice is refused with both line numbers;
  numbers in any YAML spelling are numbers (``1e-9``, which YAML 1.1 reads as a string, ``1_000``,
  ``.5``, ``+2``); binary bytes, a directory, an empty file are one clear line;
* `Section.allow`: a key the schema does not know is refused with the closest known name;
* `Section.number` / `Section.vector` with ``dim=``: ``{value: x, unit: u}`` is converted to SI
  with the unit table `UNITS`; a unit of another dimension is refused; a bare number is read in
  the SI unit, except for angles, where a bare non-zero number is refused (is it deg or rad?);
* ranges (``min``/``max`` inclusive, ``above`` exclusive) named in the error.
"""
from __future__ import annotations

import copy
import difflib
import math
import os
import re
from collections import OrderedDict
from pathlib import Path
from typing import Any, Iterable, Sequence

import yaml

CONFIG_DIR = Path(__file__).resolve().parent / "config"
SCENARIO_DIR = CONFIG_DIR / "scenarios"


class ParameterError(ValueError):
    """A parameter file or value is invalid; the message names the key and the value."""


# ---------------------------------------------------------------------------- units
_DEG = math.pi / 180.0
# dimension -> (SI unit, {spelling: factor to SI}); spellings are compared after `_norm_unit`
UNITS: dict[str, tuple[str, dict[str, float]]] = {
    "angle": ("rad", {"rad": 1.0, "deg": _DEG}),
    "angular_rate": ("rad/s", {"rad/s": 1.0, "deg/s": _DEG, "rpm": 2 * math.pi / 60}),
    "time": ("s", {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9, "min": 60.0, "h": 3600.0}),
    "frequency": ("Hz", {"Hz": 1.0, "kHz": 1e3, "MHz": 1e6, "1/s": 1.0}),
    "length": ("m", {"m": 1.0, "cm": 1e-2, "mm": 1e-3}),
    "velocity": ("m/s", {"m/s": 1.0, "mm/s": 1e-3}),
    "acceleration": ("m/s^2", {"m/s^2": 1.0, "mm/s^2": 1e-3}),
    "mass": ("kg", {"kg": 1.0, "g": 1e-3}),
    "linear_density": ("kg/m", {"kg/m": 1.0, "g/m": 1e-3}),
    "inertia": ("kg*m^2", {"kg*m^2": 1.0, "g*cm^2": 1e-7}),
    "first_moment": ("kg*m", {"kg*m": 1.0}),
    "rigidity": ("N*m^2", {"N*m^2": 1.0}),
    "dimensionless": ("1", {"1": 1.0}),
    "per_length": ("1/m", {"1/m": 1.0, "1/mm": 1e3}),
    "joint_damping": ("N*m*s/rad", {"N*m*s/rad": 1.0}),
    # d_jj = factor * sqrt(k_jj): [N s/m] / sqrt([N/m]) = sqrt(kg)
    "damping_factor": ("sqrt(kg)", {"sqrt(kg)": 1.0, "sqrt(kg/s^2)*s": 1.0}),
    "inverse_time": ("1/s", {"1/s": 1.0}),                       # Lambda (3.50), beta (3.56)
    "squared_velocity": ("m^2/s^2", {"m^2/s^2": 1.0}),           # eps (3.56)
    "elastic_damping": ("N*s/m", {"N*s/m": 1.0, "kg/s": 1.0}),   # D_Delta (3.57)
}


def units_markdown() -> str:
    """The table of `UNITS` (docs/parameters.md shows it; a test checks it is there)."""
    rows = ["| dimension | SI (a bare number) | accepted units |", "|---|---|---|"]
    for dim, (si, table) in UNITS.items():
        rows.append(f"| {dim.replace('_', ' ')} | `{si}` | "
                    f"{', '.join(f'`{u}`' for u in table)} |")
    return "\n".join(rows) + "\n"


def _norm_unit(u: str) -> str:
    u = u.strip().replace("²", "^2").replace("**", "^").replace("·", "*").replace("⋅", "*")
    u = u.replace("µ", "u").replace("μ", "u")
    return re.sub(r"\s+", "*", u)   # "kg m^2" = "kg*m^2"


def unit_factor(dim: str, unit: Any, key: str) -> float:
    """The factor taking a value in ``unit`` to the SI unit of ``dim``, else `ParameterError`."""
    si, table = UNITS[dim]
    spelled = {_norm_unit(k): v for k, v in table.items()}
    if isinstance(unit, (int, float)) and not isinstance(unit, bool) and unit == 1:
        unit = "1"
    if isinstance(unit, str) and _norm_unit(unit) in spelled:
        return spelled[_norm_unit(unit)]
    raise ParameterError(f"{key}: unit {unit!r} is not a unit of {dim.replace('_', ' ')} "
                         f"(one of: {', '.join(table)}){_did_you_mean(unit, table)}")


def _did_you_mean(word: Any, known: Iterable[str]) -> str:
    if not isinstance(word, str):
        return ""
    known = list(known)
    low = {k.lower(): k for k in known}
    if word.lower() in low:
        return f" (did you mean `{low[word.lower()]}`?)"
    close = difflib.get_close_matches(word, known, n=1, cutoff=0.6)
    if not close:   # Kp for K_p, D_delta for D_Delta: compare without case and underscores
        squash = {k.lower().replace("_", ""): k for k in known}
        close = [squash[c] for c in difflib.get_close_matches(
            word.lower().replace("_", ""), list(squash), n=1, cutoff=0.6)]
    return f" (did you mean `{close[0]}`?)" if close else ""


# ---------------------------------------------------------------------------- YAML loader
class _Map(dict):
    """A YAML mapping that remembers the line of each key and the source text of scalars."""

    lines: dict
    texts: dict
    line: int


class _DuplicateKey(yaml.YAMLError):
    pass


# YAML 1.2 floats, plus YAML 1.1's underscores: 1e-9, 1E5, .5, -2., 1_000.5, .inf, .nan
_FLOAT = re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)?\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                      |[-+]?[0-9][0-9_]*[eE][-+]?[0-9]+
                      |[-+]?\.(?:inf|Inf|INF)
                      |\.(?:nan|NaN|NAN))$""", re.X)


class StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses duplicate keys (with both lines) and reads 1e-9 as a number."""


# replace the YAML 1.1 float resolver by `_FLOAT` (the int resolver, with 1_000, stays)
StrictLoader.yaml_implicit_resolvers = {
    ch: [(tag, rx) for tag, rx in lst if tag != "tag:yaml.org,2002:float"]
    for ch, lst in yaml.SafeLoader.yaml_implicit_resolvers.items()}
StrictLoader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT,
                                   list("-+0123456789."))


def _construct_float(loader, node):
    text = loader.construct_scalar(node).replace("_", "")
    low = text.lower()
    if low in (".inf", "+.inf"):
        return math.inf
    if low == "-.inf":
        return -math.inf
    if low == ".nan":
        return math.nan
    try:
        return float(text)
    except ValueError:   # e.g. "." or "1._e": not a number after all
        return loader.construct_scalar(node)


def _construct_int(loader, node):
    try:
        return yaml.SafeLoader.construct_yaml_int(loader, node)
    except ValueError:   # more digits than Python converts (sys.get_int_max_str_digits)
        raise yaml.constructor.ConstructorError(
            None, None, f"an integer of {len(node.value)} characters is too long to read",
            node.start_mark) from None


def _construct_mapping(loader, node):
    loader.flatten_mapping(node)
    out, lines, texts = _Map(), {}, {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        try:
            hash(key)
        except TypeError:
            raise yaml.constructor.ConstructorError(
                None, None, f"unhashable key {key!r}", key_node.start_mark) from None
        line = key_node.start_mark.line + 1
        if key in out:
            raise _DuplicateKey(f"duplicate key {key!r} (line {lines[key]} and line {line})")
        out[key] = loader.construct_object(value_node, deep=True)
        lines[key] = line
        if isinstance(value_node, yaml.ScalarNode):
            texts[key] = value_node.value
    out.lines, out.texts, out.line = lines, texts, node.start_mark.line + 1
    return out


StrictLoader.add_constructor("tag:yaml.org,2002:float", _construct_float)
StrictLoader.add_constructor("tag:yaml.org,2002:int", _construct_int)
StrictLoader.add_constructor("tag:yaml.org,2002:map", _construct_mapping)


def parse_yaml(text: str, name: str = "<string>") -> Any:
    """Parse YAML text with `StrictLoader`; any error is one line starting with ``name``."""
    try:
        return yaml.load(text, Loader=StrictLoader)
    except _DuplicateKey as exc:
        raise ParameterError(f"{name}: {exc}") from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f":{mark.line + 1}" if mark is not None else ""
        what = " ".join(str(s) for s in (exc.context, exc.problem) if s)
        raise ParameterError(f"{name}{where}: malformed YAML: {what}") from None
    except yaml.YAMLError as exc:
        raise ParameterError(f"{name}: malformed YAML: {' '.join(str(exc).split())}") from None


def find_config(name: str | os.PathLike, base: Path | None = None) -> Path:
    """Resolve a config file name: an existing path, else relative to ``base``, else CONFIG_DIR."""
    p = Path(name)
    candidates = [p]
    if base is not None and not p.is_absolute():
        candidates.append(base / p)
    if not p.is_absolute():
        candidates += [CONFIG_DIR / p, SCENARIO_DIR / p]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    for c in candidates:
        if c.is_dir():
            raise ParameterError(f"{c}: is a directory, not a parameter file")
    raise ParameterError(f"parameter file {str(name)!r} not found (looked in: "
                         f"{', '.join(str(c) for c in candidates)})")


# Mappings parsed from files, by the files' bytes: the same content is parsed once per process
# (PyYAML's pure-Python parser takes 16 ms for the robot file, which every scenario and model
# load reads; the unit tests read it hundreds of times); each caller gets its own deep copy.
_PARSED: OrderedDict = OrderedDict()
_PARSED_MAX = 32


def ros_arguments(args):
    """The parameter options among a node's ROS arguments (after ``--ros-args``, until
    ``--``), in order: ``("-p", "name:=value")`` (also for ``--param``) or
    ``("--params-file", path)``; an option's value is never read as an option itself."""
    ros, i = False, 0
    while i < len(args):
        a = args[i]
        if a == "--ros-args":
            ros = True
        elif a == "--":
            ros = False
        elif ros and a in ("-p", "--param", "--params-file") and i + 1 < len(args):
            yield ("--params-file" if a == "--params-file" else "-p"), args[i + 1]
            i += 1
        i += 1


def params_file_arguments(args) -> list[str]:
    """The files given as ``--params-file FILE`` among a node's ROS arguments, in order."""
    return [v for kind, v in ros_arguments(args) if kind == "--params-file"]


def ros_parameter_entries(data: dict, namespace: str = "", depth: int = 0,
                          seen: set | None = None) -> list:
    """The node entries of a ROS 2 parameters file as rcl reads them: ``(node path, its
    ros__parameters)`` for ``<node>: {ros__parameters: ...}`` and for nodes nested under
    namespaces (``robot: {flexarm_plant: {ros__parameters: ...}}`` is ``/robot/flexarm_plant``).
    Parameter values are not searched; nesting deeper than 16 levels is not a node path, and a
    mapping met again (a YAML alias: ``a: &a {b: *a, c: *a}``) is searched once."""
    seen = set() if seen is None else seen
    found = []
    for key, value in data.items():
        if (not isinstance(value, dict) or key == "ros__parameters" or depth >= 16
                or id(value) in seen):
            continue
        seen.add(id(value))
        node = f"{namespace}/{str(key).strip('/')}"
        if isinstance(value.get("ros__parameters"), dict):
            found.append((node, value["ros__parameters"]))
        found += ros_parameter_entries(value, node, depth + 1, seen)
    return found


def load_ros_parameters_file(path: str | os.PathLike) -> dict:
    """A ROS 2 parameters file (``<node name>: {ros__parameters: {...}}``, the node name may be
    ``/**`` or nested under namespaces: `ros_parameter_entries`). rcl silently applies nothing
    from a file without such an entry, so a scenario file given as ``--params-file`` ran the
    node on its default scenario, waiting for a plant: it is refused with one line saying where
    a scenario goes."""
    data = load_yaml(path)
    if ros_parameter_entries(data):
        return data
    name = Path(path).name
    if "scenario" in data:
        hint = (f"--params-file {name}: a scenario file, not a ROS 2 parameters file (give it "
                f"as -p scenario:={path})")
        from .scenario import Scenario           # lazy: scenario.py imports this module
        try:      # the file as read, not looked up by name again (s.txt is not s.txt.yaml)
            Scenario.from_dict(data, str(path), Path(path).parent)
        except ParameterError as exc:             # what the node would say of it, too
            raise ParameterError(f"{hint}; and {exc}") from None
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException:   # its physics cannot be judged here (the
            pass                # first-use check's stand-ins: precheck.NotJudged); refused anyway
        raise ParameterError(hint)
    raise ParameterError(f"--params-file {name}: not a ROS 2 parameters file (no "
                         f"'<node name>: ros__parameters:' entry; top-level keys: "
                         f"{', '.join(map(str, list(data)[:5]))})")


def load_yaml(path: str | os.PathLike) -> dict:
    """Read a YAML mapping; a syntax error, binary bytes, an empty file or a non-mapping top
    level is one line naming the file."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except IsADirectoryError:
        raise ParameterError(f"{path}: is a directory, not a parameter file") from None
    except OSError as exc:
        raise ParameterError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ParameterError(f"{path.name}: not a YAML text file (byte {exc.start} is not "
                             "UTF-8)") from None
    if "\x00" in text:
        raise ParameterError(f"{path.name}: not a YAML text file (contains NUL bytes)")
    data = _PARSED.get(raw)
    if data is None:
        data = parse_yaml(text, path.name)
        if data is None:
            raise ParameterError(f"{path.name}: empty file (expected a mapping)")
        if not isinstance(data, dict):
            raise ParameterError(f"{path.name}: top level must be a mapping, got "
                                 f"{type(data).__name__}")
        _PARSED[raw] = data
        if len(_PARSED) > _PARSED_MAX:
            _PARSED.popitem(last=False)
    else:
        _PARSED.move_to_end(raw)
    return copy.deepcopy(data)


def plain(data: Any) -> Any:
    """``data`` with the loader's mapping class replaced by dict (for yaml.safe_dump)."""
    if isinstance(data, dict):
        return {k: plain(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [plain(v) for v in data]
    return data


# ---------------------------------------------------------------------------- sections
def _fmt(v: Any) -> str:
    return repr(plain(v))


class Section:
    """A typed view of one mapping of a parameter file, remembering its key path for errors.

    ``source`` is the file's label (``"name.yaml: "`` or ``"name.yaml"``), ``path`` the dotted key
    path of this mapping. Errors read ``name.yaml:LINE: path.key: what, got VALUE``."""

    def __init__(self, data: Any, path: str, source: str = ""):
        self.file = source.rstrip().rstrip(":")
        self.path = path
        if not isinstance(data, dict):
            raise ParameterError(f"{self._where(None)}{path or 'top level'}: expected a mapping, "
                                 f"got {_fmt(data)}")
        self.data = data

    @property
    def source(self) -> str:
        return f"{self.file}: " if self.file else ""

    def _where(self, key: str | None) -> str:
        if not self.file:
            return ""
        lines = getattr(getattr(self, "data", None), "lines", {}) or {}
        line = lines.get(key) if key is not None else getattr(getattr(self, "data", None),
                                                                 "line", None)
        return f"{self.file}:{line}: " if line else f"{self.file}: "

    def _name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def _key(self, key: str) -> str:
        return f"{self._where(key)}{self._name(key)}"

    def error(self, key: str, what: str) -> ParameterError:
        return ParameterError(f"{self._key(key)}: {what}")

    def allow(self, *known: str) -> "Section":
        """Refuse any key not in ``known``, naming the closest known one."""
        for k in self.data:
            if k not in known:
                raise ParameterError(
                    f"{self._key(k)}: unknown key{_did_you_mean(str(k), known)} (known here: "
                    f"{', '.join(known)})")
        return self

    def has(self, key: str) -> bool:
        return key in self.data

    def section(self, key: str, default: dict | None = None) -> "Section":
        if key not in self.data:
            if default is None:
                raise ParameterError(f"{self._key(key)}: missing key")
            return Section(default, self._name(key), self.file)
        v = self.data[key]
        if not isinstance(v, dict):
            raise ParameterError(f"{self._key(key)}: expected a mapping, got {_fmt(v)}")
        return Section(v, self._name(key), self.file)

    def raw(self, key: str, default: Any = ...) -> Any:
        if key not in self.data:
            if default is ...:
                raise ParameterError(f"{self._key(key)}: missing key")
            return default
        return self.data[key]

    def string(self, key: str, default: Any = ..., choices: Iterable[str] | None = None) -> str:
        v = self.raw(key, default)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and choices is not None:
            # law: 3.1 written without quotes is a YAML number: accept it only when its text
            # is one of the choices (law: 3.10 would otherwise be read as "3.1")
            text = (getattr(self.data, "texts", {}) or {}).get(key)
            v = text if text is not None else repr(v)
        if not isinstance(v, str):
            raise ParameterError(f"{self._key(key)}: expected a string, got {_fmt(v)}")
        if choices is not None and v not in choices:
            raise ParameterError(f"{self._key(key)}: {v!r} is not one of {sorted(choices)}"
                                 f"{_did_you_mean(v, choices)}")
        return v

    def _unwrap(self, key: str, v: Any, dim: str | None) -> tuple[Any, float, bool]:
        """Accept ``x`` or ``{value: x, unit: u}``; return (value, scale to SI, had a unit)."""
        if isinstance(v, dict):
            sec = Section(v, self._name(key), self.file).allow("value", "unit")
            if "value" not in v:
                raise ParameterError(f"{self._key(key)}: missing key 'value' in {_fmt(v)}")
            if "unit" not in v:
                raise ParameterError(f"{self._key(key)}: missing key 'unit' in {_fmt(v)}")
            u = v["unit"]
            if dim is None:
                raise ParameterError(f"{sec._key('unit')}: {u!r}: this value takes no unit")
            return v["value"], unit_factor(dim, u, sec._key("unit")), True
        return v, 1.0, False

    def _bare(self, key: str, v: Any, dim: str | None, had_unit: bool) -> None:
        """Angles need a unit: a bare -90 could be degrees as well as radians."""
        if had_unit or dim != "angle":
            return
        vals = v if isinstance(v, (list, tuple)) else [v]
        if any(isinstance(x, (int, float)) and not isinstance(x, bool) and x != 0 for x in vals):
            raise ParameterError(
                f"{self._key(key)}: {_fmt(v)} is an angle without a unit: write "
                f"{{value: {_fmt(v)}, unit: deg}} or unit: rad")

    def number(self, key: str, default: Any = ..., *, positive: bool = False,
               nonnegative: bool = False, dim: str | None = None, unit: str | None = None,
               min: float | None = None, max: float | None = None,
               above: float | None = None) -> float:
        dim = dim or unit
        v, scale, had = self._unwrap(key, self.raw(key, default), dim)
        self._bare(key, v, dim, had)
        return check_number(self._key(key), v, positive=positive, nonnegative=nonnegative,
                            min=min, max=max, above=above, scale=scale,
                            si=UNITS[dim][0] if dim else "")

    def vector(self, key: str, length: int, default: Any = ..., *, positive: bool = False,
               nonnegative: bool = False, dim: str | None = None, unit: str | None = None,
               min: float | None = None, max: float | None = None,
               above: float | None = None) -> list[float]:
        dim = dim or unit
        v, scale, had = self._unwrap(key, self.raw(key, default), dim)
        self._bare(key, v, dim, had)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            v = [v] * length  # a scalar applies to every element
        if not isinstance(v, (list, tuple)) or len(v) != length:
            raise ParameterError(f"{self._key(key)}: expected a list of {length} numbers, got "
                                 f"{_fmt(v)}")
        si = UNITS[dim][0] if dim else ""
        return [check_number(f"{self._key(key)}[{i}]", x, positive=positive,
                             nonnegative=nonnegative, min=min, max=max, above=above,
                             scale=scale, si=si)
                for i, x in enumerate(v)]


def as_number(v: Any) -> float | None:
    """``v`` as a float if it is a YAML number, else None (a quoted "9.81" is a string: refused,
    since quoting is how YAML says "not a number")."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    try:
        return float(v)
    except OverflowError:    # a YAML integer beyond the float range (1 and 400 zeros)
        return math.inf if v > 0 else -math.inf


def check_number(key: str, v: Any, positive: bool = False, nonnegative: bool = False, *,
                 min: float | None = None, max: float | None = None, above: float | None = None,
                 scale: float = 1.0, si: str = "") -> float:
    """``v`` (times ``scale``) as a finite float within the bounds, else `ParameterError`
    naming ``key`` and the value as written."""
    x = as_number(v)
    if x is None:
        raise ParameterError(f"{key}: expected a number, got {_fmt(v)}")
    if not math.isfinite(x):
        raise ParameterError(f"{key}: must be finite, got {_fmt(v)}")
    x *= scale
    u = f" {si}" if si and si != "1" else ""
    shown = _fmt(v) if scale == 1.0 else f"{_fmt(v)} (= {x:g}{u})"
    if positive and not x > 0:
        raise ParameterError(f"{key}: must be > 0, got {shown}")
    if nonnegative and x < 0:
        raise ParameterError(f"{key}: must be >= 0, got {shown}")
    if above is not None and not x > above:
        raise ParameterError(f"{key}: must be > {above:g}{u}, got {shown}")
    if min is not None and x < min:
        raise ParameterError(f"{key}: must be >= {min:g}{u}, got {shown}")
    if max is not None and x > max:
        raise ParameterError(f"{key}: must be <= {max:g}{u}, got {shown}")
    return x


def check_finite_vector(key: str, values: Sequence[float], length: int) -> None:
    """Reject a wrong-length or non-finite vector, naming ``key`` (used for runtime inputs too)."""
    if len(values) != length:
        raise ParameterError(f"{key}: expected {length} values, got {len(values)}")
    for i, x in enumerate(values):
        if not math.isfinite(x):
            raise ParameterError(f"{key}[{i}]: must be finite, got {x!r}")
