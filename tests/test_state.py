"""State encoder (SPEC section 2, paper Table I): every class edge, encode/decode, the compiled twin."""
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent import kernel as K
from agent.config import preset
from agent.state import StateConfig, sector

S = StateConfig()


def test_sizes():
    assert S.n_states == 7680 and S.per_d == 960 and S.n_nonterminal == 6720
    assert S.lost_index == 7680


@pytest.mark.parametrize("d,cls", [
    (0.0, 0), (4.0, 0), (4.0001, 1), (8.0, 1), (8.0001, 2), (12.0, 2), (12.0001, 3), (30.0, 3),
    (30.0001, 4), (60.0, 4), (60.0001, 5), (120.0, 5), (120.0001, 6), (240.0, 6), (240.0001, 7), (479.0, 7),
])
def test_table_one_distance_classes(d, cls):
    assert S.d_class(d) == cls


@pytest.mark.parametrize("r,zone", [
    (10.0001, 0), (40.0, 0), (40.0001, 1), (100.0, 1), (100.0001, 2), (160.0, 2), (160.0001, 3),
    (210.0, 3), (210.0001, 4), (239.999, 4),
])
def test_zone_edges(r, zone):
    assert S.zone(r) == zone


@pytest.mark.parametrize("deg,n,k", [
    (0.0, 8, 0), (22.49, 8, 0), (22.51, 8, 1), (-22.49, 8, 0), (-22.51, 8, 7), (45.0, 8, 1), (180.0, 8, 4),
    (-180.0, 8, 4), (157.6, 8, 4), (-157.4, 8, 5), (-90.0, 8, 6),
    (29.9, 6, 0), (30.1, 6, 1), (-30.1, 6, 5), (179.0, 6, 3), (-150.1, 6, 3), (-149.9, 6, 4),
])
def test_angle_sectors(deg, n, k):
    assert sector(math.radians(deg), n) == k


def test_encode_decode_round_trip_every_index():
    for i in range(S.n_states):
        d, zr, zt, th, ph = S.decode(i)
        from agent.state import compose
        assert compose(d, zr, zt, th, ph, S.n_zones, S.n_target_zones, S.theta_sectors, S.phi_sectors) == i


def test_terminal_layer_is_the_first_960_rows():
    assert all(S.decode(i)[0] == 0 for i in range(960))
    assert S.decode(960)[0] == 1


def test_target_in_the_tripod_zone_is_refused():
    with pytest.raises(ValueError, match="no target"):
        S.encode(20.0, 100.0, 30.0, 0.0, 0.0)


@given(d=st.floats(0.0, 480.0), rr=st.floats(10.01, 239.99), rt=st.floats(40.01, 239.99),
       th=st.floats(-math.pi, math.pi - 1e-9), ph=st.floats(-math.pi, math.pi - 1e-9))
def test_compiled_encoder_agrees(d, rr, rt, th, ph):
    P = K.env_params(preset("paper"))
    assert K.state_index(d, rr, rt, th, ph, P) == S.encode(d, rr, rt, th, ph)


def test_layout_id_changes_with_edges():
    assert StateConfig(zone_edges_px=(10, 40, 100, 160, 210, 225, 240)).layout_id != S.layout_id


def test_bad_state_config_names_the_key():
    with pytest.raises(ValueError, match="state.theta_sectors"):
        StateConfig(theta_sectors=7)
    with pytest.raises(ValueError, match="state.d_edges_px"):
        StateConfig(d_edges_px=(4.0, 3.0))
