"""The one configuration loader of every odvs process and tool (docs/configuration.md).

A configuration is a tree of frozen dataclasses whose field annotations are the schema: a type
and, where a value has a range, a ``msgspec.Meta`` constraint (the aliases below: ``Positive``,
``Fraction``, ``Count``, ...). Cross-field rules stay as small named checks in ``__post_init__``.
Values come in **layers**, each with a name that says where it came from::

    default < preset (learning) < file (--config) < environment (ODVS_SECTION__KEY) < flags (--set, named flags)

``load(schema, layers)`` merges them key by key, refuses unknown sections and keys, wrong types,
NaN and infinities and out-of-range values with one error format, ``ConfigError``::

    agent.toml: sarsa.alpha: expected a number <= 1, got 7.0

(the layer, the ``section.key`` as written in TOML, the problem), and returns the configuration
with a ``Provenance``: where each key's value came from, which ``odvs-... config`` prints.

Validation is msgspec's ``convert`` (strict types; ``Meta`` bounds; ``__post_init__`` runs), chosen
over pydantic for its import time and because the wire messages use it too (docs/configuration.md,
"Why msgspec"). Presets and code build configurations directly; only what users write goes
through the loader, and all of it does.
"""
from __future__ import annotations

import contextvars
import dataclasses
import functools
import math
import os
import re
import tomllib
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Iterable, Mapping

import msgspec
from msgspec import Meta

EXIT_CONFIG = 3  # every process exits with this on a refused configuration

# --- the vocabulary of constraints ------------------------------------------------------------------
Positive = Annotated[float, Meta(gt=0)]
NonNegative = Annotated[float, Meta(ge=0)]
Fraction = Annotated[float, Meta(ge=0, le=1)]  # a probability or share, [0, 1]
Step = Annotated[float, Meta(gt=0, le=1)]  # a step size, (0, 1]
Count = Annotated[int, Meta(ge=0)]
PositiveInt = Annotated[int, Meta(ge=1)]
Port = Annotated[int, Meta(ge=0, le=65535)]


def between(lo: float, hi: float) -> Any:
    """A float in [lo, hi]."""
    return Annotated[float, Meta(ge=lo, le=hi)]


def positive_up_to(hi: float) -> Any:
    """A float in (0, hi]."""
    return Annotated[float, Meta(gt=0, le=hi)]


def int_between(lo: int, hi: int) -> Any:
    """An int in [lo, hi]."""
    return Annotated[int, Meta(ge=lo, le=hi)]


# --- errors -----------------------------------------------------------------------------------------
class ConfigError(ValueError):
    """A refused configuration: ``source`` (a file, "--set", "environment ODVS_X__Y", a flag),
    ``where`` (``section.key`` as in TOML, or ``[section]``) and the problem."""

    def __init__(self, source: str, where: str = "", problem: str | None = None) -> None:
        if problem is None:  # ConfigError("bridge.lease_s: ...") from a cross-field check: the message as it is
            source, where, problem = "", "", source
        self.source, self.where, self.problem = source, where, problem
        super().__init__(": ".join(x for x in (source, where, problem) if x))


# --- the shape of a schema --------------------------------------------------------------------------
@dataclass(frozen=True)
class Schema:
    """How a configuration type is written in TOML.

    ``root``: the TOML table that holds the root type's own scalar keys (``[agent]`` for
    ``AgentConfig``); None: they are top-level keys. ``rename``: TOML section name -> field name,
    where they differ. ``refused``: TOML section -> why it may not be set in this file."""

    type: type
    root: str | None = None
    rename: Mapping[str, str] = dataclasses.field(default_factory=dict)
    refused: Mapping[str, str] = dataclasses.field(default_factory=dict)

    def field_of(self, section: str) -> str:
        return self.rename.get(section, section)

    def section_of(self, field_name: str) -> str:
        for s, f in self.rename.items():
            if f == field_name:
                return s
        return field_name

    def sections(self) -> dict[str, type]:
        """TOML section -> its dataclass type (the root's scalars are ``root``, when given)."""
        out: dict[str, type] = {}
        for name, tp in _hints(self.type).items():
            if _is_section(tp):
                out[self.section_of(name)] = _section_type(tp)
        return out

    def keys(self) -> dict[str | None, dict[str, Any]]:
        """{section or None (top level): {key: annotation}} in TOML terms."""
        cached = _KEYS.get(id(self))
        if cached is None or cached[0] is not self:
            cached = _KEYS[id(self)] = (self, self._keys())
        return cached[1]

    def _keys(self) -> dict[str | None, dict[str, Any]]:
        sections: dict[str | None, dict[str, Any]] = {}
        top: dict[str, Any] = {}
        for name, tp in _hints(self.type).items():
            if _is_section(tp):
                sections[self.section_of(name)] = dict(_hints(_section_type(tp)))
            else:
                top[name] = tp
        return {self.root: top, **sections}


_KEYS: dict[int, tuple["Schema", dict]] = {}  # Schema.keys(), computed once per schema


@functools.cache
def _hints(tp: type) -> dict[str, Any]:
    hints = typing.get_type_hints(tp, include_extras=True)
    return {f.name: hints[f.name] for f in dataclasses.fields(tp) if f.init}


def _section_type(tp: Any) -> type:
    """The type inside ``Annotated[...]`` and ``X | None``."""
    while True:
        if typing.get_origin(tp) is Annotated:
            tp = typing.get_args(tp)[0]
            continue
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if typing.get_origin(tp) in (typing.Union, types.UnionType) and len(args) == 1:
            tp = args[0]
            continue
        return tp


def _is_section(tp: Any) -> bool:
    return dataclasses.is_dataclass(_section_type(tp))


# --- every configuration object is valid ----------------------------------------------------------
_checking = contextvars.ContextVar("odvs_config_checking", default=False)  # inside a validation already


@typing.dataclass_transform(frozen_default=True)
def section(name: str | None):
    """``@section("online")`` makes a frozen dataclass of a configuration class: constructing it
    (directly, by ``dataclasses.replace`` or by the loader) checks every field's type, bound and
    finiteness against its annotation, then runs the class's own ``__post_init__`` (its cross-field
    rules). ``name`` is its TOML section, for the messages (None: a file's top level)."""

    def wrap(cls):
        own = cls.__dict__.get("__post_init__")

        def __post_init__(self) -> None:
            check(self)
            if own is not None:
                own(self)

        cls.__post_init__ = __post_init__
        cls.SECTION = name
        return dataclass(frozen=True)(cls)

    return wrap


def check(obj: Any) -> None:
    """Raise ``ConfigError`` (source: the class name) when a field of ``obj`` does not fit its
    annotation. Nested configuration objects checked themselves when they were built."""
    if _checking.get():
        return
    name = getattr(type(obj), "SECTION", None)
    values = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if f.init}  # nested objects as they are
    where = f"{name}." if name else ""
    for key, value in values.items():
        _check_finite(type(obj).__name__, f"{where}{key}", value)
    token = _checking.set(True)
    try:
        built = msgspec.convert(values, type(obj), strict=True)
        for key, value in values.items():  # in code, a nested configuration is an object, not a table
            made = getattr(built, key)
            pairs = zip(value, made) if isinstance(made, tuple) and isinstance(value, (tuple, list)) else [(value, made)]
            for i, (given, want) in enumerate(pairs):
                if given is not None and dataclasses.is_dataclass(want) and not isinstance(given, type(want)):
                    at = f"[{i}]" if isinstance(made, tuple) else ""
                    raise ConfigError(type(obj).__name__, f"{where}{key}{at}",
                                      f"expected a {type(want).__name__}, got {type(given).__name__}")
    except msgspec.ValidationError as exc:
        schema = Schema(type(obj), root=name)
        raise _explain_error(str(exc), to_toml(obj, schema), schema, {}, [], type(obj).__name__) from None
    finally:
        _checking.reset(token)


# --- layers -----------------------------------------------------------------------------------------
@dataclass
class Layer:
    """Values from one source, TOML-shaped: {section: {key: value}} and top-level keys."""

    source: str
    data: dict
    keysources: dict[str, str] = dataclasses.field(default_factory=dict)  # "section.key" -> finer source
    # values written as text (--set, the environment): a string given to a list key is a list of
    # its comma- or space-separated items (ODVS_ZENOH__CONNECT=tcp/a:7447,tcp/b:7447)
    textual: bool = False


def read_toml(path: str | Path) -> dict:
    """A TOML file as a dict; a missing, unreadable or malformed file is a ``ConfigError`` naming it."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
        return tomllib.loads(text)
    except FileNotFoundError:
        raise ConfigError(str(path), "", "no such configuration file") from None
    except OSError as e:  # a directory, no permission, ...
        raise ConfigError(str(path), "", f"cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(str(path), "", f"not valid TOML: not UTF-8 ({e.reason} at byte {e.start})") from None
    except (ValueError, RecursionError) as e:  # TOMLDecodeError; int() of > 4300 digits; deep nesting
        raise ConfigError(str(path), "", f"not valid TOML: {type(e).__name__}: {str(e)[:200]}") from None


def file_layer(path: str | Path) -> Layer:
    return Layer(str(path), read_toml(path))


def parse_value(text: str) -> Any:
    """A ``--set`` or environment value: a TOML value (``0.5``, ``true``, ``["a", "b"]``,
    ``"text"``), else the text itself as a string (``--set agent.id=va2``)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except (tomllib.TOMLDecodeError, ValueError, RecursionError):
        return text


def _put(data: dict, dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    if len(parts) == 1:
        data[parts[0]] = value
    elif len(parts) == 2:
        data.setdefault(parts[0], {})[parts[1]] = value
    else:
        raise ValueError(dotted)


def set_layer(assignments: Iterable[str], source: str = "--set") -> Layer:
    """``section.key=value`` assignments (the ``--set`` flag, repeatable)."""
    layer = Layer(source, {}, textual=True)
    for item in assignments:
        key, eq, text = item.partition("=")
        key = key.strip()
        if not eq or not key or not all(key.split(".")) or key.count(".") > 1:
            raise ConfigError(source, key or item, f"expected section.key=value, got {item!r}")
        _put(layer.data, key, parse_value(text.strip()))
        layer.keysources[key] = source
    return layer


ENV_PREFIX = "ODVS_"


def env_layer(environ: Mapping[str, str] | None = None) -> Layer:
    """Every ``ODVS_<SECTION>__<KEY>`` variable (upper case, two underscores between section and
    key) as ``section.key``; other ``ODVS_*`` variables (the image's own, e.g. ODVS_ROLE) are not
    configuration and are left alone."""
    environ = os.environ if environ is None else environ
    layer = Layer("environment", {}, textual=True)
    for name in sorted(environ):
        if not name.startswith(ENV_PREFIX) or "__" not in name:
            continue
        section, _, key = name[len(ENV_PREFIX):].partition("__")
        dotted = f"{section.lower()}.{key.lower()}"
        if not section or not key or "__" in key:
            raise ConfigError(f"environment {name}", dotted, "expected ODVS_SECTION__KEY")
        _put(layer.data, dotted, parse_value(environ[name]))
        layer.keysources[dotted] = f"environment {name}"
    return layer


def flag_layer(values: Mapping[str, Any], flags: Mapping[str, str] | None = None) -> Layer:
    """Named flags that set config keys: {"section.key": value} for the flags given (None: not
    given), ``flags`` names each key's flag for provenance."""
    layer = Layer("flags", {})
    for dotted, value in values.items():
        if value is None:
            continue
        _put(layer.data, dotted, value)
        layer.keysources[dotted] = (flags or {}).get(dotted, "flag")
    return layer


# --- provenance -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Provenance:
    """Where each ``section.key`` (as in TOML) got its value."""

    sources: Mapping[str, str]

    def of(self, dotted: str) -> str:
        return self.sources.get(dotted, "default")


def explain(cfg: Any, schema: Schema, provenance: Provenance) -> list[tuple[str, Any, str]]:
    """(section.key, value, source) for every key of the effective configuration, in schema order."""
    data = to_toml(cfg, schema)
    rows = []
    for section, keys in schema.keys().items():
        table = data.get(section, {}) if section is not None else data
        for key in keys:
            dotted = f"{section}.{key}" if section is not None else key
            rows.append((dotted, table.get(key), provenance.of(dotted)))
    return rows


def to_toml(cfg: Any, schema: Schema) -> dict:
    """The configuration as a TOML-shaped dict of plain values (``explain``, ``config --toml``)."""
    plain = msgspec.to_builtins(cfg)
    out: dict = {}
    top: dict = {}
    for name, tp in _hints(schema.type).items():
        if _is_section(tp):
            out[schema.section_of(name)] = plain[name]
        else:
            top[name] = plain[name]
    if schema.root is None:
        out.update(top)
    else:
        out[schema.root] = top
    return out


# --- the loader -------------------------------------------------------------------------------------
def load(schema: Schema, layers: Iterable[Layer], base: Any = None,
         base_sources: Mapping[str, str] | None = None) -> tuple[Any, Provenance]:
    """Merge ``layers`` (later wins, key by key) onto ``base`` (default: the type's defaults) and
    validate the result. Raises ``ConfigError`` naming the layer, the key and the problem."""
    base = schema.type() if base is None else base
    merged = to_toml(base, schema)
    sources: dict[str, str] = dict(base_sources or {})
    touched: list[tuple[str, str]] = []  # (section.key, source) in the order the layers set them
    known = schema.keys()
    for layer in layers:
        for top, value in layer.data.items():
            if top in schema.refused:
                raise ConfigError(layer.source, f"[{top}]", schema.refused[top])
            if top in known:  # a section, or the root's table ([agent])
                if not isinstance(value, dict):
                    raise ConfigError(layer.source, f"[{top}]", "must be a table")
                for key, v in value.items():
                    dotted = f"{top}.{key}"
                    src = layer.keysources.get(dotted, layer.source)
                    if key not in known[top]:
                        raise ConfigError(src, dotted, f"unknown key; known: {', '.join(sorted(known[top]))}")
                    if layer.textual and isinstance(v, str) and _is_list(known[top][key]):
                        v = [x for x in re.split(r"[,\s]+", v) if x]
                    _check_finite(src, dotted, v)
                    merged.setdefault(top, {})[key] = v
                    sources[dotted] = src
                    touched.append((dotted, src))
            elif schema.root is None and top in known[None]:
                src = layer.keysources.get(top, layer.source)
                if layer.textual and isinstance(value, str) and _is_list(known[None][top]):
                    value = [x for x in re.split(r"[,\s]+", value) if x]
                _check_finite(src, top, value)
                merged[top] = value
                sources[top] = src
                touched.append((top, src))
            else:
                names = sorted([s for s in known if s is not None] + ([] if schema.root else list(known[None])))
                what = "unknown section" if isinstance(value, dict) else "unknown key"
                where = f"[{top}]" if isinstance(value, dict) else top
                raise ConfigError(layer.source, where, f"{what}; known: {', '.join(names)}")
    obj = _to_object(merged, schema)
    token = _checking.set(True)  # convert checks every field; the objects need not check themselves again
    try:
        cfg = msgspec.convert(obj, schema.type, strict=True)
    except msgspec.ValidationError as exc:
        raise _explain_error(str(exc), merged, schema, sources, touched) from None
    except (ValueError, TypeError) as exc:
        raise ConfigError(_latest(touched), "", str(exc)) from None
    finally:
        _checking.reset(token)
    return cfg, Provenance(sources)


def convert_table(cls: type, data: dict, source: str, where: str) -> Any:
    """One table of a file whose layout is not sections of keys (an array of tables: a world's
    ``[[camera]]``) as ``cls``; values may be objects already built. Errors name ``source`` and
    ``where.key`` (the key as written: a nested field's last name)."""
    for key, value in data.items():
        if isinstance(value, dict):
            for k, v in value.items():
                _check_finite(source, f"{where}.{k}", v)
        else:
            _check_finite(source, f"{where}.{key}", value)
    token = _checking.set(True)
    try:
        return msgspec.convert(data, cls, strict=True)
    except msgspec.ValidationError as exc:
        raise _table_error(str(exc), data, source, where) from None
    finally:
        _checking.reset(token)


def _table_error(text: str, data: dict, source: str, where: str) -> ConfigError:
    problem, _, path = text.rpartition(" - at `")
    if not problem:
        problem, path = text, "$`"
    parts = [p for p in path.rstrip("`").lstrip("$").split(".") if p]
    if not parts:  # the class's own check: its message names the key when it starts with section.key
        named = re.match(r"^(\w+)\.[\w\[\].]+: ", problem)
        if named:  # "camera.id: ..." of the camera table at camera[2] -> "camera[2].id: ..."
            return ConfigError(source, "", where + problem[len(named.group(1)):])
        return ConfigError(source, where, _wording(problem))
    index = ""
    if "[" in parts[-1]:
        parts[-1], _, rest = parts[-1].partition("[")
        index = "[" + rest
    value: Any = data
    for part in parts:
        value = value.get(part) if isinstance(value, dict) else None
    if len(parts) > 1 and not isinstance(value, (dict, type(None))) or len(parts) == 1:
        got = "" if value is None else f", got {value!r}"
        return ConfigError(source, f"{where}.{parts[-1]}{index}", _wording(problem) + got)
    return ConfigError(source, where, _wording(problem))


def _wording(problem: str) -> str:
    problem = re.sub(r", got (`[^`]*`|\d+)$", "", problem)
    for a, b in _WORDS:
        problem = problem.replace(a, b)
    if problem.startswith("expected"):
        problem = re.sub(r"(\d)\.0\b", r"\1", problem)
    return problem.replace("`", "")


def _is_list(annotation: Any) -> bool:
    return typing.get_origin(_section_type(annotation)) is tuple


def _check_finite(source: str, where: str, value: Any) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(source, where, f"must be a finite number, got {value!r}")
    if isinstance(value, (list, tuple)):
        for item in value:
            _check_finite(source, where, item)


def _to_object(merged: dict, schema: Schema) -> dict:
    obj: dict = {}
    for section, table in merged.items():
        if section == schema.root and schema.root is not None:
            obj.update(table)
        elif isinstance(table, dict) and section in schema.keys():
            obj[schema.field_of(section)] = table
        else:
            obj[section] = table
    return obj


_WORDS = (("Expected `float`", "expected a number"), ("Expected `int`", "expected an integer"),
          ("Expected `str`", "expected a string"), ("Expected `bool`", "expected true or false"),
          ("Expected `array`", "expected a list"), ("Expected `object`", "expected a table"),
          ("Expected `str | null`", "expected a string"), ("Expected `int | null`", "expected an integer"),
          ("Expected `int | float`", "expected a number"),
          ("Expected `array` of length", "expected a list of length"),
          ("`float`", "a number"), ("`int`", "an integer"), ("`str`", "a string"), ("`bool`", "true or false"),
          ("`array`", "a list"), ("`null`", "nothing"))


def _explain_error(text: str, merged: dict, schema: Schema, sources: Mapping[str, str],
                   touched: list[tuple[str, str]], default: str = "default") -> ConfigError:
    problem, _, path = text.rpartition(" - at `")
    if not problem:
        problem, path = text, "$`"
    parts = [p for p in path.rstrip("`").lstrip("$").split(".") if p]
    index = ""
    if parts and "[" in parts[-1]:
        parts[-1], _, rest = parts[-1].partition("[")
        index = "[" + rest
    problem = _wording(problem)
    hints = _hints(schema.type)
    named = re.match(r"^(\w+\.\w+)\b", problem)  # a check's message starts with the key it is about
    if named and (not parts or len(parts) == 1):
        mine = [src for key, src in touched if key == named.group(1)]  # that key's own layer, else the last one
        return ConfigError(mine[-1] if mine else _latest(touched, default), "", problem)
    if not parts:  # a cross-section check of the root (__post_init__): its message names the keys
        return ConfigError(_latest(touched, default), "", problem)
    head = parts[0]
    if head in hints and _is_section(hints[head]):
        section = schema.section_of(head)
        if len(parts) == 1:  # a section's own check: its message names the keys
            return ConfigError(_latest([t for t in touched if t[0].startswith(section + ".")] or touched, default),
                               "", problem)
        key, table, annotation = parts[1], merged.get(section, {}), _hints(_section_type(hints[head])).get(parts[1])
        dotted = f"{section}.{key}"
    else:
        section, key, annotation = schema.root, head, hints.get(head)
        dotted = f"{section}.{key}" if section else key
        table = merged.get(section, {}) if section else merged
    value = table.get(key)
    if index and isinstance(value, (list, tuple)):
        try:
            value = value[int(index.strip("[]").split("]")[0])]
        except (ValueError, IndexError):
            pass
    if problem.startswith("Invalid enum value"):
        choices = _choices(annotation)
        problem = f"expected one of {', '.join(map(str, choices))}" if choices else "not one of the allowed values"
    elif "matching regex" in problem:  # a pattern with a description says what it wants in words
        said = _description(annotation, bool(index))
        problem = f"expected {said}" if said else problem
    return ConfigError(sources.get(dotted, default), dotted + index, f"{problem}, got {value!r}")


def _description(annotation: Any, item: bool) -> str | None:
    """The ``Meta(description=...)`` of an annotation (of its items, for a list's item)."""
    tp = annotation
    while typing.get_origin(tp) is Annotated and not item:
        for m in typing.get_args(tp)[1:]:
            if isinstance(m, Meta) and m.description:
                return m.description
        tp = typing.get_args(tp)[0]
    tp = _section_type(tp)
    if item and typing.get_origin(tp) is tuple and typing.get_args(tp):
        return _description(typing.get_args(tp)[0], False)
    return None


def _choices(annotation: Any) -> tuple:
    tp = _section_type(annotation)
    return typing.get_args(tp) if typing.get_origin(tp) is typing.Literal else ()


def _latest(touched: list[tuple[str, str]], default: str = "configuration") -> str:
    return touched[-1][1] if touched else default
