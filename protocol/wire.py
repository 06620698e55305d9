"""The machinery of odvs's wire messages (``protocol.messages`` declares the message types with it).

A message type is a frozen ``msgspec.Struct`` built by the ``_Schema`` metaclass: its annotations
are its wire schema, written once with the field types below (``Int``, ``Float``, ``Text``, ``ID``,
...); a value in the class body is only a default for building the message in Python. ``encode``,
``decode`` and ``try_decode`` are the codec, strict as ``protocol.messages`` describes; when a
message is refused, the functions at the end say why (a second parse, never on the path of an
accepted message).
"""
import math
import numbers
import re
from dataclasses import dataclass
from typing import (Annotated, Any, ClassVar, Final, Literal, Optional, TypeVar, Union, get_args, get_origin,
                    get_type_hints)

import msgpack
import msgspec
import msgspec.inspect as mi
from msgspec import Meta

from .keys import _ID_RE


class MessageError(ValueError):
    """Base of every refusal of a message."""


class MalformedMessageError(MessageError):
    """Not msgpack, not a map, a missing/extra key, a wrong type or an out-of-range value."""


class UnknownVersionError(MessageError):
    """A known message type with a schema version this code does not implement."""


class WrongTypeError(MessageError):
    """A valid envelope of another message type than the one expected on this key."""


def _show(value: object, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# --- field types: each annotation carries its bounds -----------------------------------------------
_ID_PATTERN: Final = "^" + _ID_RE.pattern  # msgspec searches; \Z (not $) refuses a trailing newline


def Int(lo: int, hi: int) -> Any:
    return Annotated[int, Meta(ge=lo, le=hi)]


def Float(lo: float, hi: float) -> Any:
    return Annotated[float, Meta(ge=lo, le=hi)]  # NaN and +-inf fail either bound


def Text(max_chars: int) -> Any:
    return Annotated[str, Meta(max_length=max_chars)]  # characters (code points), not bytes


def Bin(max_bytes: int) -> Any:
    return Annotated[bytes, Meta(max_length=max_bytes)]


def Items(item: type, max_items: int) -> Any:
    return Annotated[tuple[item, ...], Meta(max_length=max_items)]


def Enum(*choices: str) -> Any:
    return Literal[choices]


ID: Final = Annotated[str, Meta(pattern=_ID_PATTERN)]  # 1-64 of A-Z a-z 0-9 _ - (protocol.keys)
ANGLE: Final = Float(-math.pi - 1e-9, math.pi + 1e-9)
PIXEL: Final = Float(-1e5, 1e5)
TIME: Final = Float(0.0, 1e12)  # seconds (simulated time or Unix wall time, said per field)
VEL: Final = Float(-100.0, 100.0)
COUNT: Final = Int(0, 2**63 - 1)
TEXT: Final = Text(256)
AGENT: Final = ID
OPT_AGENT: Final = Optional[ID]


@dataclass(frozen=True)
class F:
    """One field's check as read back from its annotation (``cls.FIELDS``): kind is int, float,
    bool, str, id, bytes, list or enum. The document's tables, the tests, the constructor's type
    fixes and the error messages read it; msgspec checks the annotations themselves."""

    kind: str
    lo: float = -math.inf
    hi: float = math.inf
    max_len: int = 256
    optional: bool = False  # None allowed
    choices: tuple[str, ...] = ()
    item: type | None = None  # list of this nested struct


def _literal(hint: Any) -> tuple[str, ...]:
    """The choices of the Literal in annotation ``hint``, in the order written (msgspec sorts them)."""
    if get_origin(hint) is Literal:
        return get_args(hint)
    return next((c for a in get_args(hint) if (c := _literal(a))), ())


def _spec(owner: str, name: str, t: Any, hint: Any) -> F:
    """The F of msgspec's type info ``t`` (annotation ``hint``); a field without a bound is refused
    at import."""
    optional = False
    if isinstance(t, mi.UnionType):
        rest = [x for x in t.types if not isinstance(x, mi.NoneType)]
        if len(rest) != 1 or len(rest) == len(t.types):
            raise TypeError(f"{owner}.{name}: a union other than X | None is not a wire type")
        t, optional = rest[0], True

    def bounded(value: Any, what: str) -> Any:
        if value is None:
            raise TypeError(f"{owner}.{name}: no {what}; every wire field is bounded")
        return value

    if isinstance(t, mi.BoolType):
        return F("bool", optional=optional)
    if isinstance(t, (mi.IntType, mi.FloatType)):
        kind = "int" if isinstance(t, mi.IntType) else "float"
        return F(kind, bounded(t.ge, "lower bound"), bounded(t.le, "upper bound"), optional=optional)
    if isinstance(t, mi.StrType):
        if t.pattern == _ID_PATTERN:
            return F("id", max_len=64, optional=optional)
        return F("str", max_len=bounded(t.max_length, "max_length"), optional=optional)
    if isinstance(t, mi.LiteralType):
        choices = _literal(hint)
        return F("enum", max_len=max(len(c) for c in choices), optional=optional, choices=choices)
    if isinstance(t, mi.BytesType):
        return F("bytes", max_len=bounded(t.max_length, "max_length"), optional=optional)
    if isinstance(t, mi.VarTupleType) and isinstance(t.item_type, mi.StructType):
        item = t.item_type.cls
        if any(s.kind == "list" for s in item.FIELDS.values()):
            raise TypeError(f"{owner}.{name}: lists inside list items are not counted by _items_unique")
        return F("list", max_len=bounded(t.max_length, "max_length"), optional=optional, item=item)
    raise TypeError(f"{owner}.{name}: {t} is not a wire type of this protocol")


class _Schema(msgspec.StructMeta):
    """Builds a message type from its class body. The annotations are the wire schema; a value
    written in the class body is only a default for building the message in Python (msgspec would
    make the key optional on the wire, so the value is taken out before msgspec sees it)."""

    def __new__(mcls, name: str, bases: tuple, ns: dict, **kwargs: Any):
        defaults: dict[str, Any] = {}
        for base in reversed(bases):
            defaults.update(getattr(base, "_DEFAULTS", {}))
        for field_name, annotation in ns.get("__annotations__", {}).items():
            if field_name in ns and annotation is not ClassVar and get_origin(annotation) is not ClassVar:
                defaults[field_name] = ns.pop(field_name)
        ns["_DEFAULTS"] = defaults
        if "TYPE" in ns:
            kwargs.setdefault("tag", ns["TYPE"])
        cls = super().__new__(mcls, name, bases, ns, **kwargs)
        if cls.__struct_defaults__:  # e.g. annotations not in the class namespace: keys would be optional
            raise TypeError(f"{name}: a field has a msgspec default; every wire key must stay required")
        if not name.startswith("_"):
            _derive(cls)
            if "TYPE" in ns:
                MESSAGE_TYPES[ns["TYPE"]] = cls
        return cls

    def __call__(cls, *args: Any, **kwargs: Any):
        """Build a message: defaults filled in, each value checked by msgspec against the schema,
        numbers of other numeric types (numpy's) taken as int or float; a MalformedMessageError
        naming ``Type.field`` otherwise."""
        names = cls._NAMES
        if args:
            if len(args) > len(names):
                raise TypeError(f"{cls.__name__}() takes {len(names)} positional arguments but {len(args)} were given")
            for field_name, value in zip(names, args):
                if field_name in kwargs:
                    raise TypeError(f"{cls.__name__}() got multiple values for argument {field_name!r}")
                kwargs[field_name] = value
        values = {**cls._DEFAULTS, **kwargs}
        if values.keys() != cls._NAME_SET:
            unknown = [k for k in kwargs if k not in cls._NAME_SET]
            if unknown:
                raise TypeError(f"{cls.__name__}() got an unexpected keyword argument {unknown[0]!r}")
            missing = [n for n in names if n not in values]
            raise TypeError(f"{cls.__name__}() missing required argument(s): {', '.join(missing)}")
        _prepare(cls, values)
        if cls._ENVELOPE:
            values["ver"] = cls.VERSION
        try:
            return msgspec.convert(values, cls)
        except msgspec.ValidationError as exc:
            raise MalformedMessageError(_explain(cls, cls.__name__, str(exc), values)) from None


def _derive(cls: Any) -> None:
    """The per-type tables the constructor and the decoder use, all read from the annotations."""
    info = mi.type_info(cls)
    hints = get_type_hints(cls, include_extras=True)
    fields = [f for f in info.fields if f.name != "ver"]
    cls.FIELDS = {f.name: _spec(cls.__name__, f.name, f.type, hints[f.name]) for f in fields}
    cls._NAMES = tuple(cls.FIELDS)
    cls._NAME_SET = frozenset(cls._NAMES)
    cls._ENVELOPE = hasattr(cls, "TYPE")
    cls._PREPARE = tuple((n, _PLAIN.get(s.kind), s.kind, s.item) for n, s in cls.FIELDS.items())
    cls._ENTRIES = len(info.fields) + (1 if cls._ENVELOPE else 0)  # the type tag is no field
    cls._LISTS = tuple((n, len(s.item.FIELDS)) for n, s in cls.FIELDS.items() if s.kind == "list")
    if cls._ENVELOPE:
        # A union with a second tagged type makes msgspec require the "type" key (for one struct
        # type alone it is optional); _Absent's tag is no message type, so it matches nothing valid.
        cls._DECODER = msgspec.msgpack.Decoder(Union[cls, _Absent])
        if cls._LISTS:  # the list fields' items as raw bytes: their map headers are counted
            probe = msgspec.defstruct(f"_{cls.__name__}Items", [(n, list[msgspec.Raw]) for n, _ in cls._LISTS])
            cls._ITEMS = msgspec.msgpack.Decoder(probe)


_PLAIN: Final = {"float": float, "int": int, "bool": bool, "str": str, "id": str, "enum": str, "bytes": bytes}


def _prepare(cls: Any, values: dict) -> None:
    """What msgspec.convert alone would get wrong for values built in Python: numpy numbers (not
    int or float to msgspec), a str given for bytes (convert reads it as base64), list items of
    another type (convert builds them from maps), a set for a list, str subclasses (enum members),
    and lone surrogates (a Python str that msgpack cannot hold)."""
    for name, plain, kind, item in cls._PREPARE:
        value = values[name]
        if type(value) is plain and (plain is not str or value.isascii()) or value is None:
            continue  # the common case: already the type msgspec takes (None: convert decides)
        _prepare_one(cls, values, name, kind, item)


def _prepare_one(cls: Any, values: dict, name: str, kind: str, item: type | None) -> None:
    value = values[name]
    kind_of = type(value)
    where = f"{cls.__name__}.{name}"
    if isinstance(value, str):  # in any field: msgspec cannot even report a lone surrogate
        if kind_of is not str:
            values[name] = value = str.__str__(value)
        if not value.isascii():
            try:
                value.encode("utf-8")
            except UnicodeEncodeError as exc:
                raise MalformedMessageError(f"{where}: not valid Unicode ({exc.reason})") from None
        if kind in ("bytes", "list"):
            raise MalformedMessageError(f"{where}: expected {'bin' if kind == 'bytes' else 'a list or tuple'}, got str")
    elif kind == "float":
        if isinstance(value, numbers.Real) and kind_of is not bool:
            try:
                values[name] = float(value)
            except OverflowError:  # a Python int beyond float range (msgpack ints always fit)
                raise MalformedMessageError(f"{where}: {_show(value)} is too large for a float64") from None
    elif kind == "int":
        if isinstance(value, numbers.Integral) and kind_of is not bool:
            values[name] = int(value)
    elif kind == "bytes":
        if not isinstance(value, (bytes, bytearray, memoryview)):
            raise MalformedMessageError(f"{where}: expected bin, got {kind_of.__name__}")
    elif kind == "list":
        if not isinstance(value, (list, tuple)):
            raise MalformedMessageError(f"{where}: expected a list or tuple, got {kind_of.__name__}")
        for i, x in enumerate(value):
            if type(x) is not item:
                raise MalformedMessageError(f"{where}[{i}]: expected {item.__name__}, got {type(x).__name__}")


class _Absent(msgspec.Struct, frozen=True, forbid_unknown_fields=True, tag_field="type", tag="\x00absent"):
    """Never a message: the second member of each decoder's union (see _derive)."""


class _Message(msgspec.Struct, metaclass=_Schema, frozen=True, forbid_unknown_fields=True, tag_field="type"):
    TYPE: ClassVar[str]
    VERSION: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * 1024
    FIELDS: ClassVar[dict[str, F]]

    ver: int  # the envelope's "ver": set by the class to VERSION, checked by decode

    def __reduce__(self) -> tuple:  # pickle and copy: every field as it is, ver included
        return (_rebuild, (type(self), msgspec.structs.astuple(self)))


class _Nested(msgspec.Struct, metaclass=_Schema, frozen=True, forbid_unknown_fields=True):
    """A map inside a message (no envelope)."""

    FIELDS: ClassVar[dict[str, F]]

    def __reduce__(self) -> tuple:
        return (_rebuild, (type(self), msgspec.structs.astuple(self)))


def _rebuild(cls: type, values: tuple) -> Any:
    return msgspec.convert(dict(zip(cls.__struct_fields__, values)), cls)


# every message type, by its wire name (filled as the types are declared, in order)
MESSAGE_TYPES: Final[dict[str, type]] = {}

M = TypeVar("M")
_ENCODER: Final = msgspec.msgpack.Encoder()


def encode(msg: Any) -> bytes:
    """The wire form of a message (a msgpack map: ``type``, ``ver``, then the fields in order;
    floats as float64, bytes as bin)."""
    if not isinstance(msg, _Message):
        raise TypeError(f"encode: expected a message, got {type(msg).__name__}")
    return _ENCODER.encode(msg)


def replace(msg: M, **changes: Any) -> M:
    """A copy of ``msg`` with some fields changed, checked like any message built in Python
    (``msgspec.structs.replace`` would skip the checks)."""
    return type(msg)(**{**{n: getattr(msg, n) for n in msg.FIELDS}, **changes})  # type: ignore[attr-defined]


def _entries(buf: Any) -> int:
    """The entry count of the msgpack map whose header starts ``buf`` (-1: not a map header)."""
    head = buf[0]
    if 0x80 <= head <= 0x8F:
        return head & 0x0F
    if head == 0xDE:
        return int.from_bytes(buf[1:3], "big")
    if head == 0xDF:
        return int.from_bytes(buf[1:5], "big")
    return -1


def _items_unique(cls: Any, data: Any, msg: Any) -> bool:
    """Every map inside the list fields has as many entries as its type has fields (msgspec has
    already refused a missing or unknown key there, so one entry more is a key twice)."""
    if not any(getattr(msg, name) for name, _ in cls._LISTS):
        return True
    items = cls._ITEMS.decode(data)
    return all(_entries(memoryview(raw)) == n for name, n in cls._LISTS for raw in getattr(items, name))


def decode(cls: type[M], data: bytes | bytearray | memoryview) -> M:
    """Parse and validate ``data`` as a message of type ``cls``; raise a MessageError otherwise."""
    name = cls.TYPE  # type: ignore[attr-defined]
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MalformedMessageError(f"{name}: expected bytes, got {type(data).__name__}")
    size = data.nbytes if isinstance(data, memoryview) else len(data)
    if size > cls.MAX_BYTES:  # type: ignore[attr-defined]
        raise MalformedMessageError(f"{name}: {size} bytes exceeds the limit {cls.MAX_BYTES}")  # type: ignore[attr-defined]
    if isinstance(data, memoryview) and (data.format != "B" or not data.c_contiguous):
        data = data.tobytes()
    try:
        msg = cls._DECODER.decode(data)  # type: ignore[attr-defined]
    except (msgspec.DecodeError, ValueError, RecursionError) as exc:  # ValueError: bad UTF-8 in a key
        raise _refusal(cls, data, exc) from None
    if (type(msg) is not cls or _entries(data) != cls._ENTRIES or msg.ver != cls.VERSION  # type: ignore[attr-defined]
            or (cls._LISTS and not _items_unique(cls, data, msg))):  # type: ignore[attr-defined]
        raise _refusal(cls, data, None) from None
    return msg


def try_decode(cls: type[M], data: Any) -> tuple[M | None, MessageError | None]:
    """``decode`` for callbacks: (message, None) or (None, the typed error)."""
    try:
        return decode(cls, data), None
    except MessageError as exc:
        return None, exc
    except Exception as exc:  # noqa: BLE001 - a decoder bug must not kill a callback thread
        return None, MalformedMessageError(f"{cls.__name__}: decoder failure {type(exc).__name__}: {_show(str(exc))}")


# --- why a message was refused (never on the path of an accepted one) ------------------------------
def unique_map_hook(error: type[Exception], limit: int = 30):
    """A msgpack ``object_pairs_hook`` that refuses a map with a repeated key (raising ``error``
    naming it) instead of keeping the last value; the messages and the policy record use it."""
    def hook(pairs: list) -> dict:
        out = dict(pairs)
        if len(out) != len(pairs):
            seen: set = set()
            dup = next(k for k, _ in pairs if k in seen or seen.add(k))
            raise error(f"duplicate map key {_show(dup, limit)}")
        return out
    return hook


_unique_map = unique_map_hook(MalformedMessageError)


def _refusal(cls: Any, data: Any, exc: Exception | None) -> MessageError:
    """The error for ``data``, which msgspec refused with ``exc`` (or decoded, but with a key
    twice, no type or another version: ``exc`` None). The checks run in the documented order:
    msgpack, a map, no key twice, the envelope's type then version, missing then extra keys, values."""
    name = cls.TYPE
    if exc is not None and not isinstance(exc, msgspec.ValidationError):
        return MalformedMessageError(f"{name}: not msgpack ({type(exc).__name__}: {_show(str(exc))})")
    try:
        obj = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, use_list=True,
                              object_pairs_hook=_unique_map, max_bin_len=cls.MAX_BYTES, max_str_len=64 * 1024)
    except MessageError as err:
        return MalformedMessageError(f"{name}: {err}")
    except (ValueError, TypeError, RecursionError, msgpack.UnpackException) as err:
        return MalformedMessageError(f"{name}: not msgpack ({type(err).__name__}: {_show(str(err))})")
    if not isinstance(obj, dict):
        return MalformedMessageError(f"{name}: expected a msgpack map, got {type(obj).__name__}")
    kind, ver = obj.pop("type", None), obj.pop("ver", None)
    if kind != name:
        if isinstance(kind, str) and kind in MESSAGE_TYPES:
            return WrongTypeError(f"{name}: got a {kind!r} message on this key")
        return MalformedMessageError(f"{name}: envelope 'type' is {_show(kind)}, expected {name!r}")
    if not isinstance(ver, int) or isinstance(ver, bool):
        return MalformedMessageError(f"{name}: envelope 'ver' must be an int, got {_show(ver)}")
    if ver != cls.VERSION:
        return UnknownVersionError(f"{name}: schema version {ver} is not implemented (this code speaks {cls.VERSION})")
    missing = [k for k in cls.FIELDS if k not in obj]
    if missing:
        return MalformedMessageError(f"{name}: missing field(s) {', '.join(sorted(missing))}")
    extra = [k for k in obj if k not in cls.FIELDS]
    if extra:
        return MalformedMessageError(f"{name}: unknown field(s) {', '.join(sorted(_show(k, 30) for k in extra))}")
    if exc is not None:
        return MalformedMessageError(_explain(cls, name, str(exc), obj))
    return MalformedMessageError(f"{name}: refused, {_entries(data)} map entries for {cls._ENTRIES} keys")


_AT = re.compile(r"(.*) - at `(key` in `)?\$(.*)`", re.S)
_STEP = re.compile(r"\.([^.\[]+)|\[(\d+)\]")
_NOTHING = object()


def _explain(cls: Any, where: str, text: str, root: Any) -> str:
    """msgspec's error ``text`` said with the field's full name (``where`` + its path), and the
    refused value when ``root`` (the message's fields as a map) has it."""
    m = _AT.fullmatch(text)
    problem, is_key, path = (m.group(1), m.group(2), m.group(3)) if m else (text, None, "")
    place = where + path
    if is_key:
        return f"{place}: a map key: {problem}"
    found = re.fullmatch(r"Object missing required field `(.*)`", problem)
    if found:
        return f"{place}: missing field(s) {found.group(1)}"
    found = re.fullmatch(r"Object contains unknown field `(.*)`", problem)
    if found:
        return f"{place}: unknown field(s) {_show(found.group(1), 30)}"
    if not path:  # a rule across fields (__post_init__): its text names the field
        return problem if where == cls.__name__ and problem.startswith(f"{where}.") else f"{where}: {problem}"
    value, spec = root, None
    for field_name, index in _STEP.findall(path):
        try:
            if field_name:
                spec = (spec.item if spec is not None and spec.item else cls).FIELDS.get(field_name)
                value = value[field_name] if isinstance(value, dict) else getattr(value, field_name)
            else:
                value = value[int(index)]
        except (KeyError, IndexError, TypeError, AttributeError):
            value = _NOTHING
            break
    if value is _NOTHING:
        return f"{place}: {problem}"
    if isinstance(value, float) and not math.isfinite(value):
        return f"{place}: not finite ({value!r})"
    if spec is not None and spec.kind == "id" and "matching regex" in problem:
        problem = "not an id (1-64 of A-Z a-z 0-9 _ -)"
    elif spec is not None and spec.kind == "enum" and problem.startswith("Invalid enum value"):
        problem = f"not one of {', '.join(spec.choices)}"
    return f"{place}: {problem} (value {_show(value)})"
