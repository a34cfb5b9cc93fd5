"""Scene files: a small declarative schema, unit conversion and validation.

A scene is a TOML file whose top-level ``scene = "chute"`` key selects a schema registered by a
scene module (:func:`register_schema`). Every value is checked against its :class:`Field` before
any mesh is built; errors are :class:`~femseg.errors.FemsegError` naming the dotted key path
(``mixture.sizes[2]``, ``numerics.n_cells``). Files are parsed with :mod:`tomllib` only: no value
is ever evaluated as code, and strings with units (``"22 mm"``) are parsed by a regular expression
and a fixed unit table.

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
import math
import re
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import KW_ONLY, dataclass
from pathlib import Path
from typing import Any

from femseg.errors import FemsegError, require_choice, require_finite, require_int, require_range

__all__ = [
    "OUTPUTS",
    "TABLE",
    "UNITS",
    "Field",
    "Params",
    "Section",
    "load_scene",
    "parse_quantity",
    "register_schema",
    "registered_kinds",
    "to_jsonable",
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
_UNIT_KEYS = {symbol.replace("^", ""): symbol for symbol in UNITS}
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
        units: declared unit of a number (a key of :data:`UNITS`, e.g. ``"mm"``); such fields
            also accept strings like ``"2.2 cm"``, converted to ``units``.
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
        if self.kind not in (*_SCALAR_KINDS, *_LIST_KINDS, TABLE):
            raise TypeError(f"Field {self.name!r}: unsupported kind {self.kind!r}")
        if self.units and self.units not in UNITS:
            raise TypeError(f"Field {self.name!r}: unit {self.units!r} is not in UNITS")
        if self.choices is not None:
            object.__setattr__(self, "choices", tuple(self.choices))
        if self.required is None:
            object.__setattr__(self, "required", self.default is _MISSING)
        if self.default is not _MISSING and self.default is not None:
            self.check(self.default, self.name)  # a schema bug surfaces at import time

    def describe(self) -> str:
        """Short text of what the field accepts, e.g. ``"list[float] in mm; (0, inf)"``."""
        kind = self.kind if isinstance(self.kind, str) else getattr(self.kind, "__name__", "")
        text = str(self.kind) if self.kind in _LIST_KINDS else kind
        if self.units:
            text += f" in {self.units}"
        if self.lo is not None or self.hi is not None:
            left = "(" if self.lo_open or self.lo is None else "["
            right = ")" if self.hi_open or self.hi is None else "]"
            lo = "-inf" if self.lo is None else f"{self.lo:g}"
            hi = "inf" if self.hi is None else f"{self.hi:g}"
            text += f"; {left}{lo}, {hi}{right}"
        if self.choices:
            text += "; one of " + ", ".join(self.choices)
        return f"{text} ({self.doc})" if self.doc else text

    def _scalar(self, value: Any, path: str, kind: type) -> Any:
        if kind is bool:
            if not isinstance(value, bool):
                raise FemsegError(path, f"expected true or false, got {value!r}", "a boolean")
            return value
        if kind is str:
            if not isinstance(value, str):
                raise FemsegError(path, f"expected a string, got {value!r}", "a string")
            return value if self.choices is None else require_choice(path, value, self.choices)
        if isinstance(value, str) and self.units:
            value = parse_quantity(path, value, self.units)
        elif isinstance(value, bool) or not isinstance(value, int | float):
            allowed = f"a number in {self.units}" if self.units else "a number"
            raise FemsegError(path, f"expected a number, got {value!r}", allowed)
        if kind is int:
            return require_int(path, value, self.lo, self.hi)
        return require_range(
            path,
            value,
            self.lo,
            self.hi,
            lo_open=self.lo_open,
            hi_open=self.hi_open,
            units=self.units,
        )

    def check(self, value: Any, path: str) -> Any:
        """Return ``value`` validated and converted (lists become tuples); raise naming ``path``."""
        if self.kind in _SCALAR_KINDS:
            return self._scalar(value, path, self.kind)
        if self.kind == TABLE:
            return _check_table(value, path)
        if not isinstance(value, list | tuple):
            raise FemsegError(path, f"expected a list, got {value!r}", "a non-empty list")
        if not value:
            raise FemsegError(path, "the list is empty", "a non-empty list")
        if self.length is not None and len(value) != self.length:
            raise FemsegError(path, f"got {len(value)} entries", f"exactly {self.length} entries")
        (item_kind,) = self.kind.__args__
        return tuple(self._scalar(v, f"{path}[{k}]", item_kind) for k, v in enumerate(value))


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

    ``params.numerics.n_cells`` and ``params["numerics"]["n_cells"]`` are the same value. The
    dotted ``path`` of the table is kept for error messages raised later by scene code.
    """

    __slots__ = ("_data", "path")

    def __init__(self, data: Mapping[str, Any], path: str = "") -> None:
        object.__setattr__(self, "_data", dict(data))
        object.__setattr__(self, "path", path)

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
            raise AttributeError(f"{self.path or 'scene'} has no key {key!r}") from None

    def __setattr__(self, key: str, value: Any) -> None:
        raise AttributeError("Params are read-only")

    def __repr__(self) -> str:
        return f"Params({self._data!r})"

    def __reduce__(self) -> tuple[type, tuple[dict[str, Any], str]]:
        return (Params, (self._data, self.path))  # picklable: sent between ranks by sweeps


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
    for entry in schema.entries:
        sub = _join(path, entry.name)
        if isinstance(entry, Section):
            out[entry.name] = _validate_section(raw.get(entry.name, _MISSING), entry, sub)
        elif entry.name in raw:
            out[entry.name] = entry.check(raw[entry.name], sub)
        elif entry.required:
            raise FemsegError(sub, "missing required key", entry.describe())
        else:
            out[entry.name] = None if entry.default is _MISSING else entry.check(entry.default, sub)
    return Params(out, path)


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

_SCHEMAS: dict[str, Section] = {}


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


def load_scene(path: str | Path) -> tuple[str, Params]:
    """Read and validate a scene file.

    The top-level key ``scene`` picks the schema; ``femseg.scenes`` is imported first so that
    scene modules it imports have registered theirs.

    Args:
        path: the TOML file.

    Returns:
        ``(kind, params)``: the scene kind and its validated parameters (without ``scene``).

    Raises:
        FemsegError: unreadable file, invalid TOML, unknown scene kind (listing the registered
            ones), or any validation error.
    """
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise FemsegError("scene", f"cannot read {str(path)!r}: {err.strerror}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise FemsegError("scene", f"{str(path)!r} is not valid TOML: {err}") from None
    importlib.import_module("femseg.scenes")
    kinds = ", ".join(registered_kinds()) or "(none registered)"
    if "scene" not in raw:
        raise FemsegError("scene", "missing required top-level key", "one of " + kinds)
    kind = raw.pop("scene")
    if not isinstance(kind, str) or kind not in _SCHEMAS:
        raise FemsegError("scene", f"unknown scene kind {kind!r}", "one of " + kinds)
    return kind, validate(raw, _SCHEMAS[kind])


def to_jsonable(value: Any) -> Any:
    """Convert validated parameters to plain ``dict`` / ``list`` / scalars for ``summary.json``."""
    if isinstance(value, Mapping):
        return {str(key): to_jsonable(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(item) for item in value]
    return value
