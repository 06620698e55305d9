"""The one configuration schema: every numeric key of every section of every process refuses NaN,
infinities and values outside its declared bounds with the one error format
``<file>: <section>.<key>: <problem>``; values inside its bounds reach the configuration.

The bounds are read from the schema itself (the ``msgspec.Meta`` of each annotation), so the test
follows the schema as it grows: a key whose bound is not enforced, or an error that names another
key, fails here.
"""
from __future__ import annotations

import dataclasses
import math
import re
import typing

import msgspec
import pytest

from agent import config as learning
from agent import settings as agent_settings
from robot_bridge import config as bridge_config
from runtime.config import ConfigError, Layer, Schema, load, parse_value, section, to_toml
from runtime.options import ALL_SECTIONS
from simworld import node as sim_node
from simworld import world as sim_world

SOURCE = "site.toml"

# (name, schema, how to load one layer) for every configuration file of every process
SCHEMAS = [
    ("learning", learning.SCHEMA, lambda layers: learning.load_learning(layers)),
    ("agent", agent_settings.SCHEMA, lambda layers: agent_settings.load_agent(layers)),
    ("bridge", bridge_config.SCHEMA, lambda layers: bridge_config.load_bridge(layers)),
    ("sim", sim_node.SCHEMA, lambda layers: load(sim_node.SCHEMA, layers)),
]


def _unwrap(tp):
    """(base type, [Meta...]) of an annotation, through Annotated and X | None."""
    metas = []
    while True:
        if typing.get_origin(tp) is typing.Annotated:
            args = typing.get_args(tp)
            tp, metas = args[0], metas + [m for m in args[1:] if isinstance(m, msgspec.Meta)]
            continue
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if typing.get_origin(tp) in (typing.Union, __import__("types").UnionType) and len(args) == 1:
            tp = args[0]
            continue
        return tp, metas


def _bounds(metas) -> tuple[float, bool, float, bool]:
    lo, lo_open, hi, hi_open = -math.inf, False, math.inf, False
    for m in metas:
        if m.ge is not None:
            lo, lo_open = max(lo, m.ge), False
        if m.gt is not None:
            lo, lo_open = max(lo, m.gt), True
        if m.le is not None:
            hi, hi_open = min(hi, m.le), False
        if m.lt is not None:
            hi, hi_open = min(hi, m.lt), True
    return lo, lo_open, hi, hi_open


def _inside(x: float, b) -> bool:
    lo, lo_open, hi, hi_open = b
    return (x > lo if lo_open else x >= lo) and (x < hi if hi_open else x <= hi)


def numeric_keys(schema: Schema):
    """(section, key, kind, bounds, is_list) for every int or float key (and list of them)."""
    for sec, keys in schema.keys().items():
        for key, ann in keys.items():
            tp, metas = _unwrap(ann)
            is_list = typing.get_origin(tp) is tuple
            if is_list:
                items = typing.get_args(tp)
                if len(items) != 2 or items[1] is not Ellipsis:
                    if not items:
                        continue
                tp, metas = _unwrap(items[0])
            if tp in (int, float):
                yield sec, key, tp, _bounds(metas), is_list


CASES = []
DEFAULTS = {}
for name, schema, loader in SCHEMAS:
    plain = to_toml(loader([])[0], schema)
    for sec, key, kind, b, is_list in numeric_keys(schema):
        default = (plain[sec] if sec is not None else plain)[key]
        DEFAULTS[(name, sec, key)] = default
        CASES.append(pytest.param(name, loader, sec, key, kind, b, is_list, id=f"{name}:{sec}.{key}"))


def _with(default, is_list, value):
    """The value to write: for a list key, the default list with its first item replaced."""
    return [value, *(default or [])[1:]] if is_list else value


def _layer(sec, key, value):
    return Layer(SOURCE, {sec: {key: value}} if sec is not None else {key: value})


def _dotted(sec, key):
    return f"{sec}.{key}" if sec is not None else key


def test_the_schemas_have_many_numeric_keys():
    # the property below is only as strong as the keys it reaches
    assert len(CASES) > 150, len(CASES)


@pytest.mark.parametrize("name, loader, sec, key, kind, b, is_list", CASES)
def test_every_numeric_key_refuses_nan_inf_and_out_of_range(name, loader, sec, key, kind, b, is_list):
    where = re.escape(_dotted(sec, key))
    lo, _, hi, _ = b
    bad = [math.nan, math.inf, -math.inf]
    if lo > -math.inf:
        bad += [lo - 1.0, -1e12] if kind is float else [int(math.floor(lo)) - 1, -(10**12)]
    if hi < math.inf:
        bad += [hi + 1.0, 1e12] if kind is float else [int(math.ceil(hi)) + 1, 10**12]
    for value in bad:
        if kind is int and isinstance(value, float) and not math.isfinite(value):
            pass  # an int key given a non-finite float: refused as a non-finite number or as not an int
        v = _with(DEFAULTS[(name, sec, key)], is_list, value)
        with pytest.raises(ConfigError) as info:
            loader([_layer(sec, key, v)])
        text = str(info.value)
        assert re.match(rf"^{re.escape(SOURCE)}: {where}(\[0\])?: ", text), text
        assert "Traceback" not in text and "\n" not in text
    # a wrong type is refused in the same format
    with pytest.raises(ConfigError, match=rf"^{re.escape(SOURCE)}: {where}(\[0\])?: expected"):
        loader([_layer(sec, key, _with(DEFAULTS[(name, sec, key)], is_list, "x"))])


@pytest.mark.parametrize("name, loader, sec, key, kind, b, is_list", CASES)
def test_an_in_range_value_reaches_the_configuration_or_a_named_cross_check(name, loader, sec, key, kind, b,
                                                                              is_list):
    lo, lo_open, hi, hi_open = b
    default = DEFAULTS[(name, sec, key)]
    whole = default
    default = (default[0] if default else None) if is_list else default
    candidates = [x for x in (lo, lo + 1, hi, hi - 1, (lo + hi) / 2 if math.isfinite(lo + hi) else 0.0, 0, 1, 2,
                              *([default, default * 1.01, default * 0.99] if default is not None else []))
                  if math.isfinite(x)]
    candidates = [kind(x) if kind is float else int(round(x)) for x in candidates]
    inside = [x for x in candidates if _inside(x, b)]
    assert inside, f"no candidate inside {b}"
    reached = 0
    for value in inside:
        try:
            cfg, prov = loader([_layer(sec, key, _with(whole, is_list, value))])
        except ConfigError as exc:  # a cross-field rule (e.g. the TTL and the control period): named
            assert re.match(rf"^{re.escape(SOURCE)}: \w+\.\w+", str(exc)), str(exc)
            continue
        assert prov.of(_dotted(sec, key)) == SOURCE
        got = to_toml(cfg, dict((n, sc) for n, sc, _ in SCHEMAS)[name])
        got = (got[sec] if sec is not None else got)[key]
        assert (got[0] if is_list else got) == value
        reached += 1
    assert reached, f"no in-range value of {_dotted(sec, key)} was accepted"


def test_the_world_file_tables_refuse_nan_inf_and_out_of_range():
    base = {"camera": [{"id": "c1"}], "robot": [{"id": "r1"}]}
    for table, keys in (("world", sim_world._WORLD_KEYS), ("camera", sim_world._CAMERA_KEYS),
                        ("robot", sim_world._ROBOT_KEYS)):
        for key in keys:
            if key in ("id", "mirrored", "noise"):
                continue
            for value in (math.nan, math.inf, -math.inf):
                data = {"camera": [{"id": "c1"}], "robot": [{"id": "r1"}]}
                target = data.setdefault(table, {}) if table == "world" else data[table][0]
                target[key] = value
                with pytest.raises(ConfigError, match=rf"^w\.toml: {table}(\[0\])?\.{key}: must be a finite number"):
                    sim_world.world_from_dict(data, "w.toml")
    assert sim_world.world_from_dict(base, "w.toml").cameras[0].id == "c1"


# --- the examples a user met ----------------------------------------------------------------------
REJECTED = [  # (loader name, section.key, value, the message it gets) -- docs/configuration.md shows these
    ("learning", "reward.success", math.nan, "reward.success: must be a finite number, got nan"),
    ("learning", "actions.v_mps", [math.nan], "actions.v_mps: must be a finite number, got nan"),
    ("learning", "actions.dt_s", math.inf, "actions.dt_s: must be a finite number, got inf"),
    ("learning", "evaluation.tests", -5, "evaluation.tests: expected an integer >= 1, got -5"),
    ("learning", "adopt.min_success", 7.0, "adopt.min_success: expected a number <= 1, got 7.0"),
    ("learning", "adopt.probe_tests", -3, "adopt.probe_tests: expected an integer >= 0, got -3"),
    ("learning", "evaluation.acceptance_z", math.nan, "evaluation.acceptance_z: must be a finite number, got nan"),
    ("agent", "agent.time_scale", math.inf, "agent.time_scale: must be a finite number, got inf"),
    ("agent", "control.fresh_s", math.inf, "control.fresh_s: must be a finite number, got inf"),
    ("agent", "agent.adopt_wait_wall_s", math.inf, "agent.adopt_wait_wall_s: must be a finite number, got inf"),
]


@pytest.mark.parametrize("which, dotted, value, message", REJECTED, ids=[r[1] for r in REJECTED])
def test_the_values_once_accepted_are_refused_with_a_message_naming_file_and_key(which, dotted, value, message):
    loader = dict((n, lo) for n, _, lo in SCHEMAS)[which]
    sec, key = dotted.split(".")
    with pytest.raises(ConfigError) as info:
        loader([_layer(sec, key, value)])
    assert str(info.value) == f"{SOURCE}: {message}"


def test_every_section_name_is_known_to_the_environment_reader():
    names = set()
    for _, schema, _ in SCHEMAS[1:]:
        names |= {s for s in schema.keys() if s is not None}
    assert names == set(ALL_SECTIONS)


def test_set_values_are_toml_values_or_text():
    assert parse_value("0.5") == 0.5 and parse_value("true") is True and parse_value('["a", "b"]') == ["a", "b"]
    assert parse_value("va2") == "va2" and parse_value("tcp/127.0.0.1:7447") == "tcp/127.0.0.1:7447"
    assert parse_value("nan") != parse_value("nan")  # TOML's nan: refused later as not finite


def test_a_configuration_object_built_in_code_is_checked_too():
    @section("demo")
    class Demo:
        x: typing.Annotated[float, msgspec.Meta(gt=0)] = 1.0

    assert Demo().x == 1.0 and dataclasses.replace(Demo(), x=2.0).x == 2.0
    with pytest.raises(ConfigError, match=r"^Demo: demo\.x: expected a number > 0, got -1"):
        Demo(x=-1.0)
    with pytest.raises(ConfigError, match=r"^Demo: demo\.x: must be a finite number, got nan"):
        Demo(x=math.nan)


def test_the_configuration_guide_shows_every_refused_example_with_its_message():
    from pathlib import Path
    guide = (Path(__file__).resolve().parents[1] / "docs" / "configuration.md").read_text()
    for _, dotted, _, message in REJECTED:
        assert f"`{message}`" in guide, message
