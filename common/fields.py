"""How a message's fields are declared once and everything else follows from the declaration.

Each field of a message dataclass (``common.messages``) carries, as ``dataclasses.field``
metadata, a ``Wire``: its kind on the wire (type, bounds, shape), whether it may be null or
absent, its unit, one line of meaning, its recording columns and the monitor's series of it.
``Layout`` reads those declarations and generates, once at import, the code the codec, the
messages' own checks and the recorder run: the map an encoder writes, the decoder's one-pass
test of a value that needs no conversion, its checks with the reason of a refusal, the
recording's columns and cells, the monitor's series, and the rows of the message's table in
docs/protocol.md (tests/test_message_fields.py holds the doc to them).

The generated functions are Python source compiled with ``exec``, as ``dataclasses`` builds
``__init__``: a 1 kHz decoder then costs what the hand-written one did (``bench codec``), and a
field added to the declaration reaches the wire, the checks, the recording and the doc alike.
Written here because no library fits at that cost: msgspec's Struct checks types but not our
bounds and norms, and would be a second declaration (docs/performance.md, "The codec").
"""

from __future__ import annotations

import dataclasses
import math
import reprlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from common.errors import InvalidInput
from common.keys import ID_PATTERN

MAX_INT = 2**63 - 1
MAX_TIME_NS = 2**62  # a monotonic clock in ns reaches 2^62 after 146 years of uptime
MAX_ID_LENGTH = 64

_SHOWN = reprlib.Repr()  # (keyword arguments from Python 3.12 only)
_SHOWN.maxlevel, _SHOWN.maxstring, _SHOWN.maxother = 2, 40, 40
_SHOWN.maxlist = _SHOWN.maxdict = _SHOWN.maxtuple = 4


def shown(value: object, limit: int = 40) -> str:
    """An untrusted value as a refusal may quote it: bounded in depth and length, never raising
    (``repr`` of a list nested 1000 deep, 1001 bytes of msgpack, raised RecursionError)."""
    try:
        return _SHOWN.repr(value)[:limit]
    except Exception:  # noqa: BLE001 - whatever a crafted object's repr does
        return f"<{type(value).__name__}>"


# ----------------------------------------------------------------------------- checks of one value
def check_vector(kind: str, name: str, value: object, n: int, bound: float) -> tuple[float, ...]:
    """A tuple of ``n`` finite floats whose Euclidean norm is at most ``bound``."""
    if floats_ok(value, n, bound):  # fast path (every decoded sample, every sample the leader core builds)
        return value
    if not isinstance(value, (tuple, list)) or len(value) != n:
        raise InvalidInput(kind, f"'{name}' must be a list of {n} numbers, got {shown(value, 80)}.")
    out = []
    for x in value:
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise InvalidInput(kind, f"'{name}' must hold numbers, got {shown(x, 40)}.")
        x = float(x)
        if not math.isfinite(x):
            raise InvalidInput(kind, f"'{name}' holds a non-finite value ({x}).")
        out.append(x)
    norm = math.hypot(*out)  # as the fast path: no overflow of the squares' sum for large values
    if norm > bound:
        raise InvalidInput(kind, f"'{name}' has norm {norm:.6g}, above the bound {bound:.6g}.")
    return tuple(out)


def floats_ok(value: object, n: int, bound: float) -> bool:
    """``check_vector``'s test for a value that needs no conversion (a tuple of ``n`` floats), without
    its messages: True when ``check_vector`` would return it unchanged. The fast paths of the
    decoders and of the messages' own checks use it; anything else takes the checks that explain."""
    if value.__class__ is not tuple or len(value) != n:
        return False
    for x in value:  # (a loop: twice as fast as counting the types for these 2-6 elements)
        if x.__class__ is not float:
            return False
    norm = math.hypot(*value)  # a NaN or inf makes it NaN or inf (hypot(nan, inf) is inf): refused here
    return norm <= bound and norm < math.inf


_VALID_IDS: set[str] = set()  # ids that passed check_id (bounded: a flood of new ids is checked each time)


def id_ok(value: object) -> bool:
    """``check_id``'s test, remembered for the first 1024 valid ids."""
    if value.__class__ is not str:
        return False
    if value in _VALID_IDS:
        return True
    if ID_PATTERN.fullmatch(value) is None:
        return False
    if len(_VALID_IDS) < 1024:
        _VALID_IDS.add(value)
    return True


def check_int(kind: str, name: str, value: object, low: int = 0, high: int = MAX_INT) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidInput(kind, f"'{name}' must be an integer, got {shown(value, 40)}.")
    if not low <= value <= high:
        raise InvalidInput(kind, f"'{name}' = {value} is outside [{low}, {high}].")
    return value


def check_float(kind: str, name: str, value: object, low: float, high: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InvalidInput(kind, f"'{name}' must be a number, got {shown(value, 40)}.")
    value = float(value)
    if not (math.isfinite(value) and low <= value <= high):
        raise InvalidInput(kind, f"'{name}' = {value} is outside [{low}, {high}].")
    return value


def check_bool(kind: str, name: str, value: object) -> bool:
    if not isinstance(value, bool):
        raise InvalidInput(kind, f"'{name}' must be true or false, got {shown(value, 40)}.")
    return value


def check_id(kind: str, name: str, value: object) -> str:
    """A leader id as docs/protocol.md has it (the keys' alphabet: no space, '/', wildcard or look-alike)."""
    if value.__class__ is not str or not ID_PATTERN.fullmatch(value):
        raise InvalidInput(kind, f"'{name}' must be 1-{MAX_ID_LENGTH} letters, digits, '-' or '_'.")
    return value


# ----------------------------------------------------------------------------- kinds
@dataclass(frozen=True, slots=True)
class Kind:
    """What a field carries: ``doc`` its type as docs/protocol.md names it; ``fast`` Python source over
    ``{x}`` that is True exactly for a value ``check`` would return unchanged (None: no such test, the
    fast path calls ``check``); ``check(kind, name, value)`` the value, converted, or ``InvalidInput``
    with the reason; ``n`` its length on the wire for arrays (0: a scalar); ``text`` a text column;
    ``copy`` source over ``{x}`` for what the fast path keeps of a taken value."""

    doc: str
    fast: str | None
    check: Callable[[str, str, Any], Any]
    n: int = 0
    text: bool = False
    copy: str = "{x}"
    layout: Layout | None = None  # a nested map's own layout


def integer(high: int = MAX_INT) -> Kind:
    """An int in [0, ``high``] (no bool)."""
    return Kind("int", f"({{x}}.__class__ is int and 0 <= {{x}} <= {high})",
                lambda k, name, v: check_int(k, name, v, 0, high))  # fmt: skip


def number(low: float, high: float) -> Kind:
    """A finite float in [``low``, ``high``] (an int is converted)."""
    return Kind("float", f"({{x}}.__class__ is float and {low!r} <= {{x}} <= {high!r})",
                lambda k, name, v: check_float(k, name, v, low, high))  # fmt: skip


def _float_or_nan(kind: str, name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InvalidInput(kind, f"'{name}' must be a number.")
    value = float(value)
    if math.isinf(value):
        raise InvalidInput(kind, f"'{name}' is infinite.")
    return value


def statistic() -> Kind:
    """A float that is NaN before there is anything to compute it from (never infinite)."""
    return Kind("float", None, _float_or_nan)


def vector(n: int, bound: float) -> Kind:
    """``n`` finite floats with Euclidean norm at most ``bound``."""
    return Kind(f"float[{n}]", f"floats_ok({{x}}, {n}, {bound!r})",
                lambda k, name, v: check_vector(k, name, v, n, bound), n=n)  # fmt: skip


def flag() -> Kind:
    return Kind("bool", "({x}.__class__ is bool)", check_bool)


def flags(n: int) -> Kind:
    def check(kind: str, name: str, value: Any) -> tuple[bool, ...]:
        if not isinstance(value, tuple) or len(value) != n or not all(isinstance(b, bool) for b in value):
            raise InvalidInput(kind, f"'{name}' must be a list of {n} booleans.")
        return value

    each = " and ".join(f"{{x}}[{i}].__class__ is bool" for i in range(n))
    return Kind(f"bool[{n}]", f"({{x}}.__class__ is tuple and len({{x}}) == {n} and {each})", check, n=n)


def choice(names: tuple[str, ...]) -> Kind:
    """One of ``names``."""

    def check(kind: str, name: str, value: Any) -> str:
        if value.__class__ is not str or value not in names:
            raise InvalidInput(kind, f"'{name}' {shown(value)} is not one of {', '.join(names)}.")
        return value

    return Kind("string", f"({{x}}.__class__ is str and {{x}} in {tuple(names)!r})", check, text=True)


def ident() -> Kind:
    """A leader id (``check_id``)."""
    return Kind("string", "id_ok({x})", check_id, text=True)


def text(limit: int) -> Kind:
    """A string of at most ``limit`` characters."""

    def check(kind: str, name: str, value: Any) -> str:
        if not isinstance(value, str) or len(value) > limit:
            raise InvalidInput(kind, f"'{name}' must be a string (at most {limit} characters) or nil.")
        return value

    return Kind("string", f"({{x}}.__class__ is str and len({{x}}) <= {limit})", check, text=True)


def names() -> Kind:
    """A list of strings."""

    def check(kind: str, name: str, value: Any) -> tuple[str, ...]:
        if not isinstance(value, tuple) or not all(isinstance(a, str) for a in value):
            raise InvalidInput(kind, f"'{name}' must be a list of strings.")
        return value

    return Kind("string[]", "({x}.__class__ is tuple and all(a.__class__ is str for a in {x}))", check)


def counts() -> Kind:
    """A map of names to counts (a copy is kept)."""

    def check(kind: str, name: str, value: Any) -> dict[str, int]:
        # string keys: msgpack's bin keys pass strict_map_key
        if not isinstance(value, dict) or not all(
            type(k) is str and type(v) is int and 0 <= v <= MAX_INT for k, v in value.items()
        ):
            raise InvalidInput(kind, f"'{name}' must map kinds to counts.")
        return dict(value)

    fast = (
        "({x}.__class__ is dict and all(k.__class__ is str and v.__class__ is int and 0 <= v <= "
        + str(MAX_INT)
        + " for k, v in {x}.items()))"
    )
    return Kind("map string → int", fast, check, copy="dict({x})")


def nested(layout: Layout) -> Kind:
    """A map with ``layout``'s fields (its own names on the wire)."""
    return Kind("map", None, layout.from_wire, layout=layout)


# ----------------------------------------------------------------------------- fields
def ms_to_s(x: float) -> float | str:
    """A statistic in ms as a recording's cell in s (empty while it is NaN)."""
    return x / 1e3 if math.isfinite(x) else ""


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


REQUIRED = _Required()  # a field's default when an absent key is refused


@dataclass(frozen=True, slots=True)
class Wire:
    """One field's declaration (``wire(...)`` puts it in a dataclass field's metadata)."""

    kind: Kind
    meaning: str
    unit: str = ""
    nullable: bool = False  # null on the wire is a value (None)
    default: Any = REQUIRED  # taken when the key is absent; REQUIRED: an absent key is refused
    omit_none: bool = False  # the encoder leaves the key out when the value is None
    name: str = ""  # the key on the wire, when not the field's name
    columns: tuple[str, ...] = ()  # its recording columns (one per element)
    cell: str = "{x}"  # source over ``{x}`` of one element's cell
    unrecorded: str = ""  # why it has no columns
    plot: tuple[str, ...] = ()  # the monitor's series of it (rerun entity paths, one per element)
    plot_scale: float = 1.0  # from its unit to the series' (e.g. 1e3: N to mN)


def wire(kind: Kind, meaning: str, unit: str = "", optional: bool = False, **options: Any) -> Any:
    """A dataclass field declared for the wire (``Wire``); required on construction unless ``optional``
    (then its wire default is its default there too)."""
    spec = Wire(kind, meaning, unit, **options)
    if optional:
        return dataclasses.field(default=spec.default, metadata={"wire": spec})
    return dataclasses.field(metadata={"wire": spec})


def columns(stem: str, parts: tuple[str, ...]) -> tuple[str, ...]:
    """``stem`` formatted with each part: ``columns("tip_{}_m", ("x", "y", "z"))``."""
    return tuple(stem.format(p) for p in parts)


@dataclass(frozen=True, slots=True)
class Entry:
    name: str  # attribute
    key: str  # on the wire
    spec: Wire


def _entries(cls: type, extra: dict[str, Wire]) -> list[Entry]:
    out = []
    for f in dataclasses.fields(cls):
        spec = f.metadata.get("wire")
        if spec is None:
            if f.name == "v":
                continue
            raise TypeError(f"{cls.__name__}.{f.name} is not declared for the wire (common.fields.wire)")
        out.append(Entry(f.name, spec.name or f.name, spec))
    for name, spec in extra.items():
        out.append(Entry(name, spec.name or name, spec))
    return out


class Layout:
    """The generated code of one message (or nested map) from its fields' declarations.

    ``kind`` names it in refusals; ``version``: the map carries ``v`` (the schema version);
    ``extra``: fields carried beside the dataclass (servo_cr's echo), given to ``to_wire``;
    ``args``: fields ``to_wire`` takes as arguments instead of from the object (a send time);
    ``keys``: wire keys that differ in this message from the declaration's (an echo's origin time);
    ``checks_itself``: the class checks its fields on construction (``ServoCr``, with rules across
    fields), so the decoder ``build``s it and there is no ``fast`` test (it would not have those
    rules); otherwise there is no ``build`` (it would construct without a check).
    """

    def __init__(self, cls: type, kind: str, version: int | None = None, extra: dict[str, Wire] | None = None,
                 args: tuple[str, ...] = (), keys: dict[str, str] | None = None,
                 checks_itself: bool = False) -> None:  # fmt: skip
        self.cls, self.kind, self.version = cls, kind, version
        self.entries = [Entry(e.name, (keys or {}).get(e.name, e.key), e.spec) for e in _entries(cls, extra or {})]
        self.own = [e for e in self.entries if e.name not in (extra or {})]
        self.args = tuple(args) + tuple(extra or ())
        self.namespace = {"floats_ok": floats_ok, "id_ok": id_ok, "InvalidInput": InvalidInput, "_ABSENT": _ABSENT,
                          "cls": cls, "ms_to_s": ms_to_s}  # fmt: skip
        for e in self.entries:
            if e.spec.kind.layout is not None:
                self.namespace[f"_to_{e.name}"] = e.spec.kind.layout.to_wire
                self.namespace[f"_cells_{e.name}"] = e.spec.kind.layout.cells
        self.to_wire = self._compile("to_wire", self._to_wire_source())
        self.build = self._compile("build", self._build_source()) if checks_itself else None
        self.fast = None if checks_itself else self._compile("fast", self._fast_source())
        self.cells = self._compile("cells", self._cells_source())
        self.columns = tuple(c for e in self.entries for c in self._columns(e))
        self.text_columns = frozenset(c for e in self.entries if e.spec.kind.text for c in self._columns(e))
        if version is not None:
            self.unrecorded()  # (every field recorded or said why not)

    def series(self) -> tuple[tuple[str, int | None, str, float], ...]:
        """The monitor's series: (field, element or None for a scalar, entity path, scale)."""
        return tuple((e.name, i if e.spec.kind.n else None, path, e.spec.plot_scale)
                     for e in self.own for i, path in enumerate(e.spec.plot))  # fmt: skip

    def unrecorded(self) -> dict[str, str]:
        """Each field without recording columns (a nested one's as ``outer.inner``) and why not; a
        field with neither columns nor a reason is an error."""
        out = {}
        for e in self.entries:
            inner = e.spec.kind.layout
            if e.spec.unrecorded:
                out[e.name] = e.spec.unrecorded
            elif inner is not None and inner.columns:
                out.update({f"{e.name}.{k}": why for k, why in inner.unrecorded().items()})
            elif not e.spec.columns:
                raise TypeError(f"{self.cls.__name__}.{e.name}: neither recording columns nor a reason why not")
        return out

    # -- generation
    def _compile(self, name: str, source: str) -> Callable:
        exec(compile(source, f"<{self.cls.__name__} {name}>", "exec"), self.namespace)  # noqa: S102 - our own source
        return self.namespace.pop(name)

    def _value(self, e: Entry, x: str) -> str:
        """Source of a field's wire value from its attribute source ``x``."""
        if e.spec.kind.layout is not None:
            return f"(None if {x} is None else _to_{e.name}({x}))"
        return x

    def _to_wire_source(self) -> str:
        src = lambda e: e.name if e.name in self.args else f"m.{e.name}"  # noqa: E731
        items = [f"'v': {self.version}"] if self.version is not None else []
        items += [f"{e.key!r}: {self._value(e, src(e))}" for e in self.entries if not e.spec.omit_none]
        lines = [f"def to_wire(m{''.join(', ' + a for a in self.args)}):", f"    d = {{{', '.join(items)}}}"]
        for e in self.entries:
            if e.spec.omit_none:
                lines += [f"    if {src(e)} is not None:", f"        d[{e.key!r}] = {self._value(e, src(e))}"]
        return "\n".join([*lines, "    return d"])

    def _build_source(self) -> str:
        """``build(d)``: the object of map ``d`` as it stands, None when a required key is missing (for a
        message that checks itself on construction, as ``ServoCr``)."""
        values = [f"d[{e.key!r}]" if e.spec.default is REQUIRED else f"d.get({e.key!r}, {e.spec.default!r})"
                  for e in self.own]  # fmt: skip
        body = f"        return cls({', '.join(values)})"
        return f"def build(d):\n    try:\n{body}\n    except KeyError:\n        return None"

    def _test(self, e: Entry, x: str) -> str | None:
        """Source testing a value ``x`` of a field without conversion (None: the field has no such test)."""
        fast = e.spec.kind.fast
        if fast is None:
            return None
        test = fast.format(x=x)
        if e.spec.nullable:
            test = f"({x} is None or {test})"
        if e.spec.default is not REQUIRED:
            test = f"({x} is _ABSENT or {test})"
        return test

    def _fast_source(self) -> str:
        """``fast(d)``: the object of a map whose fields all pass their tests, else None (the checks
        then convert or explain). A nested map's field is decoded by its own layout, inside."""
        own = self.own
        lines = ["def fast(d):", "    try:"]
        for e in own:
            get = f"d[{e.key!r}]" if e.spec.default is REQUIRED else f"d.get({e.key!r}, _ABSENT)"
            lines.append(f"        {'_' + e.name} = {get}")
        lines += ["    except KeyError:", "        return None"]
        tests = [t for e in own if (t := self._test(e, "_" + e.name)) is not None]
        lines += ["    if not (" + "\n            and ".join(tests or ["True"]) + "):", "        return None"]
        for e in own:
            if e.spec.kind.fast is None:  # (nested maps, statistics): their own decoder
                x = "_" + e.name
                call = f"cls_check_{e.name}({x})"
                call = f"{x} if {x} is None else {call}" if e.spec.nullable else call
                self.namespace[f"cls_check_{e.name}"] = self._checker(e)
                lines += ["    try:", f"        {x} = {call}", "    except InvalidInput:", "        return None"]
        values = []
        for e in own:
            x = "_" + e.name
            copy = e.spec.kind.copy.format(x=x)
            if e.spec.default is not REQUIRED:
                copy = f"({e.spec.default!r} if {x} is _ABSENT else {copy})"
            values.append(copy)
        lines.append(f"    return cls({', '.join(values)})")
        return "\n".join(lines)

    def _checker(self, e: Entry) -> Callable[[Any], Any]:
        kind, name, check = self.kind, e.key, e.spec.kind.check
        if e.spec.kind.layout is not None:
            return lambda value: e.spec.kind.layout.from_wire(value, kind, name, e.spec.nullable)
        return lambda value: check(kind, name, value)

    def object_test(self, names: tuple[str, ...], source: str = "o") -> Callable:
        """A function of ``names`` (or, with ``source="o"`` and no names, of the object) that is True
        exactly when every one of those fields passes its test (``ServoCr.plainly_valid``, ``motion_ok``)."""
        chosen = [e for e in self.own if e.name in names] if names else self.own
        if names:
            args, tests = ", ".join(names), [self._test(e, e.name) for e in chosen]
        else:
            args, tests = "o", [self._test(e, f"o.{e.name}") for e in chosen]
        if None in tests:
            raise TypeError(f"{self.cls.__name__}: a field without a one-pass test")
        return self._compile("test", f"def test({args}):\n    return (" + "\n        and ".join(tests) + ")")

    def _cell(self, e: Entry, x: str) -> str:
        """Source of a field's cells (starred for several) from its attribute source ``x``."""
        spec, n = e.spec, len(self._columns(e))
        if spec.kind.layout is not None:
            return f"*(('',) * {n} if {x} is None else _cells_{e.name}({x}))"
        if spec.kind.n:
            if spec.cell == "{x}":
                value = x
            else:
                value = "(" + ", ".join(spec.cell.format(x=f"{x}[{i}]") for i in range(spec.kind.n)) + ",)"
            return f"*(('',) * {n} if {x} is None else {value})" if spec.nullable else f"*{value}"
        value = spec.cell.format(x=x)
        return f"('' if {x} is None else {value})" if spec.nullable else value

    def _columns(self, e: Entry) -> tuple[str, ...]:
        if e.spec.kind.layout is not None:
            return e.spec.kind.layout.columns
        return e.spec.columns

    def _cells_source(self) -> str:
        recorded = [e for e in self.own if self._columns(e)]
        body = ", ".join(self._cell(e, f"m.{e.name}") for e in recorded)
        return f"def cells(m):\n    return [{body}]"

    # -- checked decoding
    def from_wire(self, d: Any, kind: str | None = None, name: str | None = None, nullable: bool = False) -> Any:
        """The object of map ``d``, every field checked with the reason of a refusal (``kind``, ``name``
        and ``nullable``: where a nested map sits, and whether nil may stand for it there)."""
        kind = kind or self.kind
        if self.version is None:
            fast = self.fast(d) if d.__class__ is dict else None
            if fast is not None:
                return fast
            if not isinstance(d, dict):
                raise InvalidInput(kind, f"'{name}' must be a map{' or nil' if nullable else ''}.")
        values = {}
        for e in self.own:
            label = f"{name}.{e.key}" if name else e.key
            if e.key in d:
                value = d[e.key]
            elif e.spec.default is not REQUIRED:
                values[e.name] = e.spec.default
                continue
            else:
                raise InvalidInput(kind, f"field '{e.key}' is missing.")
            if value is None and e.spec.nullable:
                values[e.name] = None
            elif e.spec.kind.layout is not None:
                values[e.name] = e.spec.kind.layout.from_wire(value, kind, label, e.spec.nullable)
            else:
                values[e.name] = e.spec.kind.check(kind, label, value)
        return self.cls(**values)

    def doc_rows(self) -> list[str]:
        """The rows of the message's table in docs/protocol.md (``field | type | unit | required | meaning``)."""
        rows = [f"| `v` | int | | yes | schema version, `{self.version}` |"] if self.version is not None else []
        for e in self.entries:
            spec = e.spec
            kind = spec.kind.doc + (" or nil" if spec.nullable else "")
            required = "yes" if spec.default is REQUIRED and not spec.omit_none else "no"
            unit = f" {spec.unit} " if spec.unit else " "
            rows.append(f"| `{e.key}` | {kind} |{unit}| {required} | {spec.meaning} |")
        return rows


_ABSENT = object()
