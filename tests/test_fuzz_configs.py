"""Property-based fuzzing of every configuration loader (issue 6, part 3): a valid configuration
with random keys/values merged in (strings, ints, floats incl. nan/inf, bools, lists, nested
tables), and random bytes as file content, must load or raise ValueError (or the module's
ValueError subclass) whose message names the file and/or the key -- no other exception type.

Reproducible: ``derandomize=True`` and no example database.
"""
from __future__ import annotations

import dataclasses
import json
import math
import tempfile
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent import config as learning_config
from agent import settings as agent_settings
from robot_bridge import config as bridge_config
from runtime.config import file_layer
from simworld import world

FUZZ = settings(database=None, derandomize=True, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
TMP = Path(tempfile.mkdtemp(prefix="odvs-fuzz-configs-"))
WORLDS = Path(world.__file__).with_name("worlds")

# --- values TOML can hold ----------------------------------------------------------------------------
toml_text = st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=12)
toml_scalars = st.one_of(
    st.booleans(), st.integers(-(2**63), 2**63 - 1),
    st.sampled_from([0, 1, -1, 2**31, 2**63 - 1, -(2**63), 10**18]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, -0.0, 0.0, 1e308, 5e-324, 0.5, 1.0]),
    toml_text, st.sampled_from(["", "paper", "va1", "peer", "client", "tcp/127.0.0.1:7447", "udp", "x" * 200]),
)
toml_values = st.recursive(
    toml_scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(toml_text, inner, max_size=3)),
    max_leaves=8,
)


def _key(k: str) -> str:
    return json.dumps(k, ensure_ascii=True)


def dumps(value) -> str:
    """A TOML value as an inline literal (enough for round-tripping fuzz documents)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=True)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(dumps(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_key(k)} = {dumps(v)}" for k, v in value.items()) + "}"
    raise TypeError(type(value))


def document(data: dict) -> str:
    return "".join(f"{_key(k)} = {dumps(v)}\n" for k, v in data.items())


def test_dumps_round_trips():
    doc = {"a": {"b": [1, 2.5, "x\n\"", {"c": True}], "n": math.inf}, "s": "é\x01"}
    assert tomllib.loads(document(doc)) == doc


# --- mutation of a valid configuration ---------------------------------------------------------------
@st.composite
def merged(draw, base: dict, sections: dict[str, list[str]], list_sections: tuple[str, ...] = ()):
    """``base`` with 1-3 random changes: a known key of a known section (or a random key, or a
    random section) set to a random value, a key deleted, or a whole section replaced."""
    data = json.loads(json.dumps(base))
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["known", "known", "known", "unknown_key", "unknown_section", "section", "delete"]))
        section = draw(st.sampled_from(sorted(sections)))
        if op == "unknown_section":
            data[draw(toml_text)] = draw(toml_values)
            continue
        if op == "section":
            data[section] = draw(toml_values)
            continue
        table = data.get(section)
        if section in list_sections:
            if not isinstance(table, list) or not table:
                data[section] = table = [{}]
            table = draw(st.sampled_from(table))
        if not isinstance(table, dict):
            data[section] = table = {}
        if op == "delete":
            if table:
                del table[draw(st.sampled_from(sorted(table)))]
            continue
        key = draw(st.sampled_from(sections[section])) if op == "known" and sections[section] else draw(toml_text)
        table[key] = draw(toml_values)
    return data


FORBIDDEN = (UnicodeError, KeyError, IndexError, TypeError, OverflowError, RecursionError, MemoryError)


def expect_ok_or_value_error(call, *names: str):
    """Run ``call``; a refusal must be a ValueError (not a disguised UnicodeError etc.) naming one
    of ``names`` (the file or source) -- returns the result or None."""
    try:
        return call()
    except ValueError as exc:
        assert not isinstance(exc, FORBIDDEN), f"{type(exc).__name__} leaked: {exc}"
        assert any(n in str(exc) for n in names), f"error names none of {names}: {exc}"
        return None


def _fields(cls) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def _write(name: str, content: bytes | str) -> Path:
    path = TMP / name
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    return path


random_file = st.one_of(
    st.binary(max_size=200),
    st.sampled_from([b"\xff\xfe[agent]\n", b"[agent]\nid = \"\xe9\"\n", b"a = [" * 2000, b"a = {" * 2000,
                     b"[" * 5000, b"x = 1" + b"0" * 5000, b"\x00", b"[a]\n[a]\n"]),
    toml_text.map(str.encode),
)


# --- agent.settings: load_agent_config / agent_config_from_dict ---------------------------------------
AGENT_SECTIONS = {s: list(keys) for s, keys in agent_settings.SCHEMA.keys().items()}
AGENT_BASE = tomllib.loads((WORLDS / "demo_agent.toml").read_text()) | {"agent": {"id": "va1", "robot": "r1"}}


@settings(FUZZ, max_examples=300)
@given(data=merged(AGENT_BASE, AGENT_SECTIONS))
def test_agent_config_from_dict(data):
    expect_ok_or_value_error(lambda: agent_settings.agent_config_from_dict(data, source="fuzz.toml"), "fuzz.toml")


@settings(FUZZ, max_examples=60)
@given(data=merged(AGENT_BASE, AGENT_SECTIONS))
def test_load_agent_config_toml(data):
    path = _write("agent.toml", document(data))
    expect_ok_or_value_error(lambda: agent_settings.load_agent_config(path), str(path))


@settings(FUZZ, max_examples=60)
@given(content=random_file)
def test_load_agent_config_random_bytes(content):
    path = _write("agent_raw.toml", content)
    expect_ok_or_value_error(lambda: agent_settings.load_agent_config(path), str(path))


# --- agent.config: load_config / config_from_dict / read_toml (the learning preset) ------------------
LEARN_SECTIONS = {s: _fields(type(getattr(learning_config.preset("paper"), s))) for s in learning_config.SECTIONS}


@settings(FUZZ, max_examples=300)
@given(data=merged({"preset": "paper"}, LEARN_SECTIONS),
       top=st.sampled_from([None, "paper", "tuned", "nope", 3]))
def test_learning_config_from_dict(data, top):
    if top is not None:
        data["preset"] = top
    expect_ok_or_value_error(lambda: learning_config.config_from_dict(data, source="learn.toml"), "learn.toml")


@settings(FUZZ, max_examples=60)
@given(content=random_file)
def test_learning_load_config_random_bytes(content):
    path = _write("learn_raw.toml", content)
    expect_ok_or_value_error(lambda: learning_config.load_config(path), str(path))


def test_read_toml_refuses_non_utf8_naming_the_file():
    # Found by test_learning_load_config_random_bytes: invalid UTF-8 escaped read_toml as a bare
    # UnicodeDecodeError ("'utf-8' codec can't decode byte 0xff ...") that named no file.
    path = _write("latin1.toml", b"[agent]\nid = \"\xe9\"\n")
    with pytest.raises(ValueError, match="latin1.toml") as info:
        learning_config.read_toml(path)
    assert not isinstance(info.value, UnicodeError)
    with pytest.raises(ValueError, match="cannot read"):
        learning_config.read_toml(TMP)  # a directory


@pytest.mark.parametrize("section,key,value", [
    ("actions", "v_mps", ["fast"]),  # str in a float tuple
    ("actions", "w_deg_s", [[1.0]]),
    ("actions", "v_mps", [True]),
])
def test_learning_config_bad_list_items_name_the_key(section, key, value):
    # Found by test_learning_config_from_dict: v_mps = ["fast"] leaked TypeError
    # ("'<=' not supported between instances of 'str' and 'int'").
    with pytest.raises(ValueError, match=f"learn.toml: {section}.{key}"):
        learning_config.config_from_dict({section: {key: value}}, source="learn.toml")


# --- robot_bridge.config ------------------------------------------------------------------------------
BRIDGE_SECTIONS = {s: list(keys) for s, keys in bridge_config.SCHEMA.keys().items() if s is not None}
BRIDGE_BASE = tomllib.loads((WORLDS / "sim_robot_bridge.toml").read_text())


@settings(FUZZ, max_examples=300)
@given(data=merged(BRIDGE_BASE, {"bridge": BRIDGE_SECTIONS["bridge"]}))
def test_bridge_config_from_dict(data):
    bridge = data.get("bridge")
    if not isinstance(bridge, dict):
        bridge = {"robot": bridge}
    expect_ok_or_value_error(lambda: bridge_config.bridge_config_from_dict(bridge, source="bridge.toml"),
                             "bridge.toml")


def _load_bridge_file(path):
    return bridge_config.load_bridge([file_layer(path)])


@settings(FUZZ, max_examples=120)
@given(data=merged(BRIDGE_BASE, BRIDGE_SECTIONS))
def test_bridge_toml_sections(data):
    path = _write("bridge.toml", document(data))
    expect_ok_or_value_error(lambda: _load_bridge_file(path), str(path))


@settings(FUZZ, max_examples=60)
@given(content=random_file)
def test_bridge_toml_random_bytes(content):
    path = _write("bridge_raw.toml", content)
    expect_ok_or_value_error(lambda: _load_bridge_file(path), str(path))


# --- simworld.world ------------------------------------------------------------------------------------
WORLD_BASE = tomllib.loads((WORLDS / "demo.toml").read_text())
WORLD_SECTIONS = {"world": list(world._WORLD_KEYS), "camera": list(world._CAMERA_KEYS),
                  "robot": list(world._ROBOT_KEYS)}


@settings(FUZZ, max_examples=300)
@given(data=merged(WORLD_BASE, WORLD_SECTIONS, list_sections=("camera", "robot")))
def test_world_from_dict(data):
    expect_ok_or_value_error(lambda: world.world_from_dict(data, source="w.toml"), "w.toml")


@settings(FUZZ, max_examples=60)
@given(data=merged(WORLD_BASE, WORLD_SECTIONS, list_sections=("camera", "robot")))
def test_load_world_toml(data):
    path = _write("world.toml", document(data))
    expect_ok_or_value_error(lambda: world.load_world(path), path.name)


@settings(FUZZ, max_examples=60)
@given(content=random_file)
def test_load_world_random_bytes(content):
    path = _write("world_raw.toml", content)
    expect_ok_or_value_error(lambda: world.load_world(path), path.name)


# --- runtime.session.SessionConfig -------------------------------------------------------------------
@settings(FUZZ, max_examples=200)
@given(kw=st.dictionaries(st.sampled_from(["mode", "listen", "connect", "multicast", "lease_ms"]),
                          st.one_of(toml_values, toml_values.map(lambda v: tuple(v) if isinstance(v, list) else v)),
                          max_size=3))
def test_session_config(kw):
    # Through the agent's TOML path (the way a user reaches it): [zenoh] values are type-checked first.
    expect_ok_or_value_error(lambda: agent_settings.agent_config_from_dict({"zenoh": kw}, source="s.toml"), "s.toml")


@pytest.mark.parametrize("content", [b"\x80", b"a = {" * 2000, b"x = 1" + b"0" * 5000])
def test_toml_loaders_refuse_hostile_files_naming_them(content):
    # Found by the *_random_bytes fuzzers: invalid UTF-8 leaked UnicodeDecodeError (read_toml,
    # load_world); 2000 nested inline tables leaked RecursionError from tomllib; a 5000-digit
    # integer leaked tomllib's bare int() ValueError (no file name) from every TOML loader.
    path = _write("hostile.toml", content)
    for load in (learning_config.load_config, agent_settings.load_agent_config, world.load_world,
                 bridge_config.load_bridge_config):
        with pytest.raises(ValueError, match="hostile.toml") as info:
            load(path)
        assert not isinstance(info.value, FORBIDDEN)


def test_learning_config_unknown_preset_names_the_source():
    # Found by test_learning_config_from_dict: preset = "nope" raised "unknown preset 'nope'" with no file name.
    with pytest.raises(ValueError, match=r"learn.toml: preset: unknown preset 'nope'"):
        learning_config.config_from_dict({"preset": "nope"}, source="learn.toml")


@pytest.mark.parametrize("kw, key", [({"listen": 5}, "zenoh.listen"), ({"connect": {"tcp/a:1": 1}}, "zenoh.connect"),
                                     ({"lease_ms": True}, "zenoh.lease_ms")])
def test_session_config_refuses_wrong_types_by_key(kw, key):
    from runtime.session import SessionConfig

    with pytest.raises(ValueError, match=key):
        SessionConfig(**kw)
