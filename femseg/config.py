"""Scene files: a small declarative schema, unit conversion and validation.

A scene is a TOML file whose top-level ``scene = "chute"`` key selects a scene module through
:data:`SCENE_MODULES` (kind -> module name, so the valid kinds are known without importing
DOLFINx); the module registers its schema at import (:func:`register_schema`). Every value is
checked against its :class:`Field` before any mesh is built; errors are
:class:`~femseg.errors.FemsegError` naming the dotted key path (``mixture.sizes[2]``,
``numerics.n_cells``). Files are parsed with :mod:`tomllib` only: no value is ever evaluated as
code, and strings with units (``"22 mm"``) are parsed by a regular expression and a fixed unit
table.

One unit system (SPEC section 8). A bare number in a scene file is in the *file unit* of its
dimension (:data:`FILE_UNITS`): every length is mm, flow rates and diffusivities mm^2/s,
velocities mm/s, densities kg/m^3, angles deg, times s, rates 1/s. A string with a unit
(``"0.69 m"``) is converted. A :class:`Field`'s ``units`` is the unit the *scene* receives the
value in (its internal unit, e.g. ``"m"``): bare file numbers are converted to it, and its
``default``, ``lo`` and ``hi`` are given in it; messages and :meth:`Field.describe` speak in
file units. ``heap.W = 690`` is therefore 690 mm whatever unit the heap scene computes in.

Example::

    SCHEMA = Section(
        "chute",
        Section("mixture", Field("sizes", list[float], units="mm", lo=0, lo_open=True)),
        Section("numerics", Field("n_cells", int, default=200, lo=2)),
    )
    register_schema("chute", SCHEMA)
    kind, params = load_scene("demos/chute.toml")
    params.numerics.n_cells, params["mixture"]["sizes"]
"""

from __future__ import annotations

import difflib
import importlib
import importlib.util
import math
import re
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import KW_ONLY, dataclass
from pathlib import Path
from typing import Any

from femseg.errors import FemsegError, require_choice, require_finite, require_int, require_range

__all__ = [
    "FILE_UNITS",
    "OUTPUTS",
    "SCENE_MODULES",
    "TABLE",
    "UNITS",
    "Field",
    "Params",
    "Section",
    "defaulted_keys",
    "key_path",
    "load_scene",
    "parse_quantity",
    "parse_value",
    "read_toml",
    "register_scene",
    "register_schema",
    "registered_kinds",
    "scene_kinds",
    "scene_module_name",
    "schema_of",
    "to_jsonable",
    "units_of",
    "validate",
]

TABLE = "table"
"""Field kind for a free-form table of scalars (e.g. PETSc options ``ksp_type = "gmres"``)."""

# Unit table: symbol -> (dimension, factor to the SI unit of that dimension). Kept small on
# purpose; "^" is optional in input ("mm2/s" == "mm^2/s").
UNITS: dict[str, tuple[str, float]] = {
    "m": ("length", 1.0),
    "cm": ("length", 1e-2),
    "mm": ("length", 1e-3),
    "um": ("length", 1e-6),
    "m^2/s": ("area/time", 1.0),
    "cm^2/s": ("area/time", 1e-4),
    "mm^2/s": ("area/time", 1e-6),
    "m/s": ("velocity", 1.0),
    "cm/s": ("velocity", 1e-2),
    "mm/s": ("velocity", 1e-3),
    "kg/m^3": ("density", 1.0),
    "g/cm^3": ("density", 1e3),
    "rad/s": ("rate", 1.0),
    "1/s": ("rate", 1.0),
    "deg/s": ("rate", math.pi / 180.0),
    "rpm": ("rate", 2.0 * math.pi / 60.0),
    "s": ("time", 1.0),
    "ms": ("time", 1e-3),
    "min": ("time", 60.0),
    "h": ("time", 3600.0),
    "rad": ("angle", 1.0),
    "deg": ("angle", math.pi / 180.0),
}
FILE_UNITS: dict[str, str] = {
    "length": "mm",
    "area/time": "mm^2/s",
    "velocity": "mm/s",
    "density": "kg/m^3",
    "rate": "1/s",
    "time": "s",
    "angle": "deg",
}
"""The unit of a bare number in a scene file, per dimension (SPEC section 8)."""

_UNIT_KEYS = {symbol.replace("^", ""): symbol for symbol in UNITS}
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
_QUANTITY = re.compile(r"^\s*([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)\s*(\S.*?)\s*$")
_SCALAR_KINDS = (float, int, str, bool)
_LIST_KINDS = (list[float], list[int], list[str])
_MISSING: Any = object()
_OPTION_KEY = re.compile(r"^[A-Za-z0-9_]+$")


def _units_of(dimension: str) -> list[str]:
    return [symbol for symbol, (dim, _) in UNITS.items() if dim == dimension]


def parse_quantity(path: str, text: str, units: str) -> float:
    """Convert a string such as ``"22 mm"`` or ``"5.1 mm^2/s"`` to a number in ``units``.

    Args:
        path: dotted key path reported in errors.
        text: number followed by a unit symbol from :data:`UNITS`.
        units: the field's declared unit (a key of :data:`UNITS`).

    Raises:
        FemsegError: malformed text, unknown unit, or a unit of another dimension.
    """
    dimension, target = UNITS[units]
    accepted = f"a number in {units}, or a string with one of " + ", ".join(_units_of(dimension))
    match = _QUANTITY.match(text)
    if match is None:
        raise FemsegError(path, f"cannot read {text!r} as a quantity", accepted)
    symbol = _UNIT_KEYS.get(match.group(2).replace(" ", "").replace("^", "").replace("²", "2"))
    if symbol is None:
        raise FemsegError(path, f"unknown unit {match.group(2)!r}", accepted)
    if UNITS[symbol][0] != dimension:
        raise FemsegError(path, f"unit {symbol!r} is not a {dimension}", accepted)
    return require_finite(path, match.group(1)) * (UNITS[symbol][1] / target)


def file_unit(units: str) -> str:
    """The scene-file unit of the dimension of ``units`` (``"m"`` -> ``"mm"``)."""
    return FILE_UNITS[UNITS[units][0]]


def parse_value(path: str, text: str | float, units: str) -> float:
    """A number in the file unit of ``units`` from a bare number or a string with a unit.

    ``parse_value("delta", "2.2 cm", "mm") == 22.0``; ``parse_value("delta", "22", "mm") == 22.0``.
    Used for command-line values, which accept what scene files accept.

    Raises:
        FemsegError: naming ``path``, for text that is neither.
    """
    unit = file_unit(units)
    if isinstance(text, str):
        try:
            number = float(text)
        except ValueError:
            return parse_quantity(path, text, unit)
        return require_finite(path, number)
    return require_finite(path, text)


@dataclass(frozen=True)
class Field:
    """One scene-file key and the rule that validates it.

    Args:
        name: key name inside its section.
        kind: ``float``, ``int``, ``str``, ``bool``, ``list[float]``, ``list[int]``,
            ``list[str]`` or :data:`TABLE`. Bounds and choices apply to each list element.
        default: value (in ``units``) used when the key is absent.
        required: the key must be present; defaults to ``True`` when no default is given.
            An absent optional key without a default validates to ``None``.
        lo, hi, lo_open, hi_open: numeric bounds, in ``units``.
        choices: allowed strings for ``str`` / ``list[str]`` fields.
        units: the unit the scene receives the number in (a key of :data:`UNITS`, e.g.
            ``"mm"``). In the file a bare number is in the file unit of its dimension
            (:data:`FILE_UNITS`: lengths mm) and a string such as ``"2.2 cm"`` is converted;
            ``default``, ``lo`` and ``hi`` are in ``units``.
        length: exact list length, if fixed.
        doc: one-line description, shown when a required key is missing.
    """

    name: str
    kind: Any
    _: KW_ONLY
    default: Any = _MISSING
    required: bool | None = None
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[str, ...] | None = None
    units: str = ""
    length: int | None = None
    doc: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME.match(self.name):
            raise TypeError(f"Field {self.name!r}: names are letters, digits and underscores, "
                            "starting with a letter")
        if self.kind not in (*_SCALAR_KINDS, *_LIST_KINDS, TABLE):
            raise TypeError(f"Field {self.name!r}: unsupported kind {self.kind!r}")
        if self.units and self.units not in UNITS:
            raise TypeError(f"Field {self.name!r}: unit {self.units!r} is not in UNITS")
        if self.choices is not None:
            object.__setattr__(self, "choices", tuple(self.choices))
        if self.required is None:
            object.__setattr__(self, "required", self.default is _MISSING)
        if self.default is not _MISSING and self.default is not None:
            self.check(self.default, self.name, given=False)  # schema bugs surface at import

    @property
    def _ratio(self) -> float:
        """File-unit numbers per ``units`` number (1000 for ``"m"``; 1 without units)."""
        if not self.units:
            return 1.0
        return UNITS[self.units][1] / UNITS[file_unit(self.units)][1]

    def _file_bounds(self) -> tuple[float | None, float | None]:
        lo = None if self.lo is None else self.lo * self._ratio
        hi = None if self.hi is None else self.hi * self._ratio
        return lo, hi

    def describe(self) -> str:
        """Short text of what the field accepts, e.g. ``"list[float] in mm; (0, inf)"``."""
        kind = self.kind if isinstance(self.kind, str) else getattr(self.kind, "__name__", "")
        text = str(self.kind) if self.kind in _LIST_KINDS else kind
        if self.units:
            text += f" in {self.units if self._ratio == 1.0 else file_unit(self.units)}"
        if self.lo is not None or self.hi is not None:
            lo_f, hi_f = self._file_bounds()
            left = "(" if self.lo_open or self.lo is None else "["
            right = ")" if self.hi_open or self.hi is None else "]"
            lo = "-inf" if lo_f is None else f"{lo_f:g}"
            hi = "inf" if hi_f is None else f"{hi_f:g}"
            text += f"; {left}{lo}, {hi}{right}"
        if self.choices:
            text += "; one of " + ", ".join(self.choices)
        return f"{text} ({self.doc})" if self.doc else text

    def _scalar(self, value: Any, path: str, kind: type, given: bool) -> Any:
        if kind is bool:
            if not isinstance(value, bool):
                raise FemsegError(path, f"expected true or false, got {value!r}", "a boolean")
            return value
        if kind is str:
            if not isinstance(value, str):
                raise FemsegError(path, f"expected a string, got {value!r}", "a string")
            return value if self.choices is None else require_choice(path, value, self.choices)
        if isinstance(value, str) and self.units and given:
            value = parse_quantity(path, value, file_unit(self.units))
        elif isinstance(value, bool) or not isinstance(value, int | float):
            allowed = f"a number in {file_unit(self.units)}" if self.units else "a number"
            if self.units and self._ratio == 1.0:
                allowed = f"a number in {self.units}"
            raise FemsegError(path, f"expected a number, got {value!r}", allowed)
        if kind is int:
            return require_int(path, value, self.lo, self.hi)
        if not given or self._ratio == 1.0:
            return require_range(path, value, self.lo, self.hi, lo_open=self.lo_open,
                                 hi_open=self.hi_open, units=self.units)
        lo, hi = self._file_bounds()
        value = require_range(path, value, lo, hi, lo_open=self.lo_open, hi_open=self.hi_open,
                              units=file_unit(self.units))
        return value / self._ratio

    def check(self, value: Any, path: str, *, given: bool = True) -> Any:
        """Return ``value`` validated and converted (lists become tuples); raise naming ``path``.

        ``given=False`` checks a schema default (a number already in ``units``).
        """
        if self.kind in _SCALAR_KINDS:
            return self._scalar(value, path, self.kind, given)
        if self.kind == TABLE:
            return _check_table(value, path)
        if not isinstance(value, list | tuple):
            raise FemsegError(path, f"expected a list, got {value!r}", "a non-empty list")
        if not value:
            raise FemsegError(path, "the list is empty", "a non-empty list")
        if self.length is not None and len(value) != self.length:
            raise FemsegError(path, f"got {len(value)} entries", f"exactly {self.length} entries")
        (item_kind,) = self.kind.__args__
        return tuple(self._scalar(v, f"{path}[{k}]", item_kind, given)
                     for k, v in enumerate(value))


def _check_table(value: Any, path: str) -> Params:
    if not isinstance(value, Mapping):
        raise FemsegError(path, f"expected a table, got {value!r}", "a TOML table")
    out = {}
    for key, item in value.items():
        sub = f"{path}.{key}"
        if not _OPTION_KEY.match(key):
            raise FemsegError(sub, "invalid key", "letters, digits and underscores")
        if isinstance(item, float):
            item = require_finite(sub, item)
        elif not isinstance(item, str | int | bool):
            raise FemsegError(sub, f"expected a scalar, got {item!r}", "a string, number or bool")
        out[key] = item
    return Params(out, path)


@dataclass(frozen=True)
class Section:
    """A TOML table of :class:`Field` and nested :class:`Section` entries.

    Args:
        name: table name (the top-level schema's name is the scene kind).
        *entries: its fields and subsections.
        optional: if the table is absent, validate to ``None`` instead of to its defaults.
        many: the key holds an array of such tables (``[[outputs.probe]]``), validated to a tuple.
        doc: one-line description.
    """

    name: str
    entries: tuple[Field | Section, ...]
    optional: bool = False
    many: bool = False
    doc: str = ""

    def __init__(
        self,
        name: str,
        *entries: Field | Section,
        optional: bool = False,
        many: bool = False,
        doc: str = "",
    ) -> None:
        if not _NAME.match(name):
            raise TypeError(f"Section {name!r}: names are letters, digits and underscores, "
                            "starting with a letter")
        names = [entry.name for entry in entries]
        duplicates = {n for n in names if names.count(n) > 1}
        if duplicates:
            raise TypeError(f"Section {name!r}: duplicate keys {sorted(duplicates)}")
        for key, value in zip(
            ("name", "entries", "optional", "many", "doc"),
            (name, entries, optional, many, doc),
            strict=True,
        ):
            object.__setattr__(self, key, value)


class Params(Mapping[str, Any]):
    """Validated, read-only scene parameters: a mapping that also allows attribute access.

    ``params.numerics.n_cells`` and ``params["numerics"]["n_cells"]`` are the same value; every
    key is reachable as an attribute (``params.numerics.path`` is the key ``path``) except the
    mapping methods ``get``, ``items``, ``keys`` and ``values``, which need item access. The
    table's own dotted key path, kept for messages raised later by scene code, is
    :func:`key_path`; the keys filled in from schema defaults are :func:`defaulted_keys`.
    """

    __slots__ = ("_data", "_key_path", "_defaulted")

    def __init__(self, data: Mapping[str, Any], path: str = "",
                 defaulted: frozenset[str] = frozenset()) -> None:
        object.__setattr__(self, "_data", dict(data))
        object.__setattr__(self, "_key_path", path)
        object.__setattr__(self, "_defaulted", frozenset(defaulted))

    def __getitem__(self, key: str) -> Any:
        return self._data[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __getattr__(self, key: str) -> Any:
        try:
            return self._data[key]
        except KeyError:
            raise AttributeError(f"{self._key_path or 'scene'} has no key {key!r}") from None

    def __setattr__(self, key: str, value: Any) -> None:
        raise AttributeError("Params are read-only")

    def __repr__(self) -> str:
        return f"Params({self._data!r})"

    def __reduce__(self) -> tuple[type, tuple[dict[str, Any], str, frozenset[str]]]:
        # picklable: sent between ranks by sweeps
        return (Params, (self._data, self._key_path, self._defaulted))


def key_path(params: Params) -> str:
    """The dotted key path of a validated table inside its scene file (``""`` at top level)."""
    return params._key_path


def defaulted_keys(params: Params) -> list[str]:
    """Dotted key paths whose value came from the schema's default, not from the file."""
    out = []
    for key, value in params.items():
        path = _join(key_path(params), key)
        if key in params._defaulted:
            out.append(path)
        if isinstance(value, Params):
            out += defaulted_keys(value)
        elif isinstance(value, tuple) and value and isinstance(value[0], Params):
            for item in value:
                out += defaulted_keys(item)
    return out


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def validate(raw: Mapping[str, Any], schema: Section, *, path: str = "") -> Params:
    """Validate a parsed TOML table against ``schema``.

    Args:
        raw: the table (from :func:`tomllib.loads`).
        schema: the section describing it.
        path: dotted path of ``raw`` inside the file (``""`` at top level).

    Returns:
        Read-only :class:`Params` with every key of the schema: given values converted to the
        declared units, defaults filled in, optional absent keys ``None``.

    Raises:
        FemsegError: naming the key path of the first unknown key (with the closest known key
            suggested), missing required key, wrong type, wrong unit, non-finite or
            out-of-range value, or empty list.
    """
    if not isinstance(raw, Mapping):
        raise FemsegError(path or schema.name, f"expected a table, got {raw!r}", "a TOML table")
    known = [entry.name for entry in schema.entries]
    for key in raw:
        if key not in known:
            close = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise FemsegError(_join(path, key), f"unknown key{hint}", "one of " + ", ".join(known))
    out: dict[str, Any] = {}
    defaulted = set()
    for entry in schema.entries:
        sub = _join(path, entry.name)
        if isinstance(entry, Section):
            out[entry.name] = _validate_section(raw.get(entry.name, _MISSING), entry, sub)
        elif entry.name in raw:
            out[entry.name] = entry.check(raw[entry.name], sub)
        elif entry.required:
            raise FemsegError(sub, "missing required key", entry.describe())
        elif entry.default is _MISSING:
            out[entry.name] = None
        else:
            out[entry.name] = entry.check(entry.default, sub, given=False)
            defaulted.add(entry.name)
    return Params(out, path, frozenset(defaulted))


def _validate_section(value: Any, section: Section, path: str) -> Any:
    if value is _MISSING:
        if section.optional:
            return None
        return () if section.many else validate({}, section, path=path)
    if not section.many:
        return validate(value, section, path=path)
    if not isinstance(value, list):
        raise FemsegError(path, "expected an array of tables", f"[[{path}]] entries")
    return tuple(validate(item, section, path=f"{path}[{k}]") for k, item in enumerate(value))


OUTPUTS = Section(
    "outputs",
    Field("fields", bool, default=True, doc="write VTX field output (ParaView)"),
    Field("profiles", bool, default=True, doc="write CSV profiles"),
    Field("figures", bool, default=True, doc="write PNG figures"),
    Field("every", int, default=1, lo=1, doc="write fields every this many steps"),
    doc="what a run writes to its output directory (shared by all scenes)",
)
"""Standard ``[outputs]`` section; scene schemas may include it as an entry."""

SCENE_MODULES: dict[str, str] = {
    "chute": "femseg.scenes.chute",
    "heap": "femseg.scenes.heap",
    "tumbler": "femseg.scenes.tumbler",
    "hopper_kinematics": "femseg.scenes.hopper_kinematics",
    "modulated_heap": "femseg.scenes.modulated_heap",
    "hopper": "femseg.scenes.hopper",
}
"""Scene kind -> module that registers its schema and defines ``run`` (:func:`register_scene`).
Only kinds whose module is installed are offered (:func:`scene_kinds`)."""

_SCHEMAS: dict[str, Section] = {}


def register_scene(kind: str, module: str) -> None:
    """Make ``scene = "<kind>"`` load ``module`` (a plug-in scene outside femseg.scenes)."""
    if not isinstance(kind, str) or not _NAME.match(kind):
        raise ValueError(f"scene kind {kind!r}: letters, digits and underscores")
    SCENE_MODULES[kind] = module


def scene_module_name(kind: str) -> str | None:
    """The module of scene ``kind`` if it is known and installed, else ``None``."""
    name = SCENE_MODULES.get(kind) if isinstance(kind, str) else None
    if name is None:
        return None
    try:
        return name if importlib.util.find_spec(name) is not None else None
    except ModuleNotFoundError:
        return None


def scene_kinds() -> list[str]:
    """Every valid scene kind: installed modules of :data:`SCENE_MODULES` and registered schemas
    (found without importing any scene module, so without DOLFINx)."""
    return sorted({k for k in SCENE_MODULES if scene_module_name(k)} | set(_SCHEMAS))


def schema_of(kind: str) -> Section:
    """The schema of scene ``kind``, importing its module if needed.

    Raises:
        FemsegError: ``scene``, listing the valid kinds, if there is no such scene.
    """
    if kind not in _SCHEMAS and isinstance(kind, str):
        module = scene_module_name(kind)
        if module is not None:
            importlib.import_module(module)
    if not isinstance(kind, str) or kind not in _SCHEMAS:
        raise FemsegError("scene", f"unknown scene kind {kind!r}",
                          "one of " + (", ".join(scene_kinds()) or "(none installed)"))
    return _SCHEMAS[kind]


def register_schema(kind: str, schema: Section) -> None:
    """Register the schema of scene ``kind`` (called once by each scene module at import).

    Raises:
        ValueError: if another schema is already registered under ``kind``.
    """
    if _SCHEMAS.get(kind, schema) is not schema:
        raise ValueError(f"a different schema is already registered for scene {kind!r}")
    _SCHEMAS[kind] = schema


def registered_kinds() -> list[str]:
    """Names of the registered scene kinds, sorted."""
    return sorted(_SCHEMAS)


def read_toml(path: str | Path) -> dict[str, Any]:
    """The parsed TOML file ``path`` (parsed only: :mod:`tomllib`, nothing evaluated).

    Raises:
        FemsegError: ``scene``, for a file that cannot be read or is not TOML.
    """
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise FemsegError("scene", f"cannot read {str(path)!r}: {err.strerror}",
                          "an existing, readable scene file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise FemsegError("scene", f"{str(path)!r} is not valid TOML: {err}",
                          'a TOML file (key = value lines, [section] headers, strings in "")'
                          ) from None


def load_scene(path: str | Path) -> tuple[str, Params]:
    """Read and validate a scene file (works in any program, not only the CLI).

    The top-level key ``scene`` picks the schema; its module (:data:`SCENE_MODULES`) is imported
    to register it.

    Args:
        path: the TOML file.

    Returns:
        ``(kind, params)``: the scene kind and its validated parameters (without ``scene``).

    Raises:
        FemsegError: unreadable file, invalid TOML, unknown scene kind (listing the registered
            ones), or any validation error.
    """
    raw = read_toml(path)
    if "scene" not in raw:
        kinds = ", ".join(scene_kinds()) or "(none installed)"
        raise FemsegError("scene", 'missing required top-level key scene = "<kind>"',
                          "one of " + kinds)
    kind = raw.pop("scene")
    return kind, validate(raw, schema_of(kind))


def units_of(schema: Section, path: str = "") -> dict[str, str]:
    """Dotted key path -> the unit its validated value is in, for every field with a unit.

    Keys of arrays of tables (``many``) read ``data[].r``.
    """
    out: dict[str, str] = {}
    for entry in schema.entries:
        sub = _join(path, entry.name)
        if isinstance(entry, Section):
            out.update(units_of(entry, f"{sub}[]" if entry.many else sub))
        elif entry.units:
            out[sub] = entry.units
    return out


def to_jsonable(value: Any) -> Any:
    """Convert validated parameters to plain ``dict`` / ``list`` / scalars for ``summary.json``."""
    if isinstance(value, Mapping):
        return {str(key): to_jsonable(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(item) for item in value]
    return value
