"""The parameter schemas: single-value rules, cross-field rules via the core, YAML round trip."""

import math

import pytest
import yaml

from piezo_control.core.params import Param, ParamError, Schema
from piezo_control.core.schemas import CONTROLLER, GAIN_NAMES, TRAJECTORY, gains_from
from piezo_sim.config import paper_yaml, main as config_main
from piezo_sim.core.schema import PLANT, STAGE_NAMES

SCHEMAS = (CONTROLLER, TRAJECTORY, PLANT)


def test_param_float_accepts_int_and_normalises():
    p = Param("k_p", 5000.0, "gain")
    assert p.check(6000) == 6000.0 and isinstance(p.check(6000), float)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_param_float_refuses_non_finite(value):
    with pytest.raises(ParamError, match="k_p=.*must be finite"):
        Param("k_p", 1.0, "gain").check(value)


def test_param_open_lower_bound():
    p = Param("alpha", 0.01, "a", low=0.0, low_open=True)
    assert p.check(1e-9) == 1e-9
    with pytest.raises(ParamError, match=r"alpha=0.0: must be > 0"):
        p.check(0.0)


def test_param_closed_range_message():
    p = Param("bits", 16, "b", low=1, high=32)
    with pytest.raises(ParamError, match=r"bits=33: must be in \[1, 32\]"):
        p.check(33)


def test_param_types_are_strict():
    with pytest.raises(ParamError, match="must be a bool"):
        Param("flag", True, "f").check(1)
    with pytest.raises(ParamError, match="must be a number"):
        Param("x", 1.0, "x").check(True)
    with pytest.raises(ParamError, match="must be an integer"):
        Param("n", 1, "n").check(1.5)
    with pytest.raises(ParamError, match="must be one of a, b"):
        Param("s", "a", "s", choices=("a", "b")).check("c")


def test_param_array_length_and_elements():
    p = Param("K_inv", (1.0, 1.0, 1.0, 1.0), "K", length=4, low=0.0, low_open=True)
    assert p.check([1, 2, 3, 4]) == (1.0, 2.0, 3.0, 4.0)
    with pytest.raises(ParamError, match="must have 4 elements"):
        p.check([1.0, 2.0])
    with pytest.raises(ParamError, match="element 2 must be > 0"):
        p.check([1.0, 1.0, -1.0, 1.0])


def test_every_default_passes_its_own_rules():
    for s in SCHEMAS:
        s.validate({})  # builds the core object from the defaults


def test_unknown_parameter_is_an_error():
    with pytest.raises(ParamError, match="unknown parameter of node 'robust_adaptive_controller'"):
        CONTROLLER.validate({"kp": 1.0})


def test_cross_field_rule_of_eq20_is_reported_by_name():
    # d >= delta_v_hd + epsilon_robust: 20 < 30 + 1
    with pytest.raises(ParamError) as info:
        CONTROLLER.validate({"d": 20.0})
    assert info.value.name == "d"
    assert "31" in str(info.value)


def test_controller_defaults_are_the_papers_section_vi_values():
    g = gains_from(CONTROLLER.defaults())
    assert (g.k_p, g.k_v, g.epsilon, g.alpha, g.m_eq) == (5000.0, 200.0, 1e-6, 1e-2, 0.1)
    assert (g.boundary_layer, g.delta_v_hd, g.epsilon_robust, g.d, g.k_s, g.f_e) == \
        (0.16, 30.0, 1.0, 31.0, 150.0, 0.0)
    assert g.K_inv == (6.5e5,) * 4 and g.phi_hat_0 == (0.0,) * 4


def test_every_gain_and_stage_field_is_a_parameter():
    assert set(GAIN_NAMES) <= set(CONTROLLER.by_name)
    assert set(STAGE_NAMES) <= set(PLANT.by_name)


def test_yaml_section_matching_forms():
    doc = {"/**": {"ros__parameters": {"fs": 1000.0}},
           "/**/robust_adaptive_controller": {"ros__parameters": {"k_p": 1.0, "fs": 2000.0}},
           "robust_adaptive_controller": {"ros__parameters": {"k_v": 2.0, "use_sim_time": True}},
           "piezo_plant": {"ros__parameters": {"m": 9.0}}}
    # specific beats wildcard; use_sim_time is rclpy's, not ours; other nodes' sections ignored
    assert CONTROLLER.section_of(doc) == {"fs": 2000.0, "k_p": 1.0, "k_v": 2.0}


def test_paper_yaml_round_trips_to_the_defaults(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text(paper_yaml())
    for s in SCHEMAS:
        assert s.load_yaml(str(path)) == s.defaults()


def test_paper_yaml_floats_are_written_as_floats():
    # rclpy refuses an integer YAML value for a parameter declared double: 5000 must be 5000.0
    doc = yaml.safe_load(paper_yaml())
    params = doc["/**/robust_adaptive_controller"]["ros__parameters"]
    assert isinstance(params["k_p"], float) and isinstance(params["qos_depth"], int)
    assert all(isinstance(v, float) for v in params["K_inv"])


def test_generated_files_are_up_to_date():
    assert config_main(["--check"]) == 0


def test_load_yaml_errors_are_clear(tmp_path):
    with pytest.raises(ParamError, match="params_file=.*cannot be read"):
        CONTROLLER.load_yaml(str(tmp_path / "missing.yaml"))
    bad = tmp_path / "bad.yaml"
    bad.write_text("robust_adaptive_controller: {ros__parameters: {alpha: -1.0}}\n")
    with pytest.raises(ParamError, match="alpha=-1.0"):
        CONTROLLER.load_yaml(str(bad))


def test_duplicate_names_rejected():
    with pytest.raises(ValueError, match="duplicate"):
        Schema("n", [Param("a", 1.0, ""), Param("a", 2.0, "")], lambda v: v)
