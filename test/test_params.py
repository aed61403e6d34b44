"""The parameter schemas: single-value rules, cross-field rules via the core, YAML round trip;
params files: the one key matcher agrees with rcl, and the nodes and ``simulate`` read a file
alike (unknown names refused from a node's own section, only warned about from a shared one)."""

import math

import pytest
import yaml

from piezo_control.core.params import Param, ParamError, Schema
from piezo_control.core.schemas import CONTROLLER, GAIN_NAMES, TRAJECTORY, gains_from
from piezo_control.interfaces import params_files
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


# --- params files: the one key matcher (interfaces.params_files), checked against rcl ------
# node keys of a params file, and fully qualified node names; rcl decides which key reaches
# which node, the matcher must agree on every pair
KEYS = ("/**", "/*", "/**/name", "/*/name", "/x/name", "name", "/name", "/x/*", "/x/**",
        "/y/name", "/**/other", "/x/y/name", "/**/y/name", "/x/**/name", "/x/*/name")
NODES = ("/name", "/x/name", "/x/y/name", "/other", "/y/name")


def _marker(i: int) -> str:
    return f"m{i}"


def _rcl_overrides(path: str, fqn: str) -> set:
    """The parameter names rcl gives the real rclpy node ``fqn`` from the params file."""
    rclpy = pytest.importorskip("rclpy")
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions
    from piezo_control.ros import compat
    ns, _, name = fqn.rpartition("/")
    ctx = Context()
    rclpy.init(args=["prog", "--ros-args", "--params-file", path], context=ctx, domain_id=0,
               signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node(name, namespace=ns or "/", context=ctx,
                                 start_parameter_services=False, enable_rosout=False)
        try:
            return set(compat.parameter_overrides(node))
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_the_matcher_agrees_with_rcl_on_every_key_and_node(tmp_path):
    doc = {key: {"ros__parameters": {_marker(i): i}} for i, key in enumerate(KEYS)}
    doc["x"] = {"y": {"name": {"ros__parameters": {"nested": 1}}}}      # the nested form
    path = tmp_path / "keys.yaml"
    path.write_text(yaml.safe_dump(doc))
    for fqn in NODES:
        ours = set(params_files.node_values([doc], fqn))
        assert ours == _rcl_overrides(str(path), fqn) - {"use_sim_time"}, fqn
    # and the table means what it says (not both sides empty)
    assert set(params_files.node_values([doc], "/x/y/name")) == {
        "m0", "m2", "m8", "m11", "m12", "m13", "m14", "nested"}


def test_a_section_names_a_node_or_reaches_it_by_a_wildcard():
    assert params_files.names_the_node("/*/name", "/x/name")
    assert params_files.names_the_node("name", "/name")
    assert not params_files.names_the_node("/**", "/x/name")
    assert not params_files.names_the_node("/x/*", "/x/name")


def test_later_and_named_sections_win_and_rclpy_own_names_are_left_out():
    doc = {"/**": {"ros__parameters": {"fs": 1000.0, "shared": 1}},
           "/**/robust_adaptive_controller": {"ros__parameters": {"k_p": 1.0, "fs": 2000.0}},
           "robust_adaptive_controller": {"ros__parameters": {"k_v": 2.0, "use_sim_time": True}},
           "piezo_plant": {"ros__parameters": {"m": 9.0}}}
    assert params_files.node_params(CONTROLLER, [doc]) == {"fs": 2000.0, "k_p": 1.0, "k_v": 2.0}


def _write(tmp_path, doc, name="p.yaml") -> str:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc))
    return str(path)


def test_an_unknown_name_is_refused_from_the_nodes_section_and_dropped_from_a_wildcard(tmp_path):
    own = _write(tmp_path, {"/**/robust_adaptive_controller": {"ros__parameters": {"k_pp": 1.0}}})
    with pytest.raises(ParamError, match="k_pp=1.0: unknown parameter"):
        params_files.load_schema_values(CONTROLLER, own)
    shared = _write(tmp_path, {"/**": {"ros__parameters": {"command_delay_samples": 1}}},
                    "s.yaml")                  # the plant's, shared with the controller
    assert params_files.load_schema_values(CONTROLLER, shared) == CONTROLLER.defaults()


def test_paper_yaml_round_trips_to_the_defaults(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text(paper_yaml())
    for s in SCHEMAS:
        assert params_files.load_schema_values(s, str(path)) == s.defaults()


def test_simulate_reads_a_namespaced_section_only_in_that_namespace(tmp_path):
    from piezo_sim import simulate
    path = _write(tmp_path, {"/*/robust_adaptive_controller": {"ros__parameters": {"k_p": 1234.0}}})
    assert simulate.load(path, []).controller_values["k_p"] == CONTROLLER.defaults()["k_p"]
    assert simulate.load(path, [], "/x").controller_values["k_p"] == 1234.0
    assert simulate.load(path, [], "/x/y").controller_values["k_p"] == CONTROLLER.defaults()["k_p"]


CONTROLLER_MOD = "piezo_control.nodes.controller"
PLANT_MOD = "piezo_sim.nodes.plant"


def test_the_node_reads_the_namespaced_section_as_simulate_does(tmp_path, node_procs,
                                                                ros_probe):
    path = _write(tmp_path, {"/*/robust_adaptive_controller": {"ros__parameters": {"k_p": 1234.0}}})
    for ns in ("/x", "/"):
        node_procs(CONTROLLER_MOD, "--ros-args", "--params-file", path, "-r", f"__ns:={ns}",
                   name=f"controller{ns.replace('/', '_')}")
        fqn = f"{ns.rstrip('/')}/robust_adaptive_controller"
        got = ros_probe.get_parameters(fqn, ["k_p"])["k_p"]
        from piezo_sim import simulate
        assert got == simulate.load(path, [], ns).controller_values["k_p"], ns
    assert got == CONTROLLER.defaults()["k_p"] != 1234.0     # the root node: not its section


def test_an_unknown_name_in_the_nodes_own_section_refuses_start(tmp_path, node_procs):
    path = _write(tmp_path, {"/**/piezo_plant": {"ros__parameters": {"k_s": 1.0}}})
    plant = node_procs(PLANT_MOD, "--ros-args", "--params-file", path, name="plant")
    assert plant.wait_exit(60.0) == 2
    assert plant.stderr().strip().splitlines() == [
        "piezo_plant: invalid parameter k_s=1.0: unknown parameter of this node"]


def test_an_unknown_name_in_a_wildcard_section_only_warns_once(tmp_path, node_procs, ros_probe):
    import signal
    path = _write(tmp_path, {"/**": {"ros__parameters": {"k_s": 1.0, "k_p": 6000.0}}})
    plant = node_procs(PLANT_MOD, "--ros-args", "--params-file", path, name="plant")
    ros_probe.wait_for_node("piezo_plant", timeout=60.0)
    ros_probe.spin_for(0.5)
    plant.send(signal.SIGINT)
    assert plant.wait_stopped(20.0)[0] == 0
    err = plant.stderr()
    warnings = [line for line in err.splitlines() if "does not have" in line]
    assert len(warnings) == 1 and "[WARN]" in warnings[0], err
    assert warnings[0].endswith("shared with other nodes: k_p, k_s") and "Traceback" not in err


def test_paper_yaml_floats_are_written_as_floats():
    # rclpy refuses an integer YAML value for a parameter declared double: 5000 must be 5000.0
    doc = yaml.safe_load(paper_yaml())
    params = doc["/**/robust_adaptive_controller"]["ros__parameters"]
    assert isinstance(params["k_p"], float) and isinstance(params["qos_depth"], int)
    assert all(isinstance(v, float) for v in params["K_inv"])


def test_generated_files_are_up_to_date():
    assert config_main(["--check"]) == 0


def test_params_file_errors_are_clear(tmp_path):
    with pytest.raises(ParamError, match="params_file=.*cannot be read"):
        params_files.load_schema_values(CONTROLLER, str(tmp_path / "missing.yaml"))
    bad = tmp_path / "bad.yaml"
    bad.write_text("robust_adaptive_controller: {ros__parameters: {alpha: -1.0}}\n")
    with pytest.raises(ParamError, match="alpha=-1.0"):
        params_files.load_schema_values(CONTROLLER, str(bad))
    broken = tmp_path / "broken.yaml"
    broken.write_text("a: [\n")
    with pytest.raises(ParamError, match="params_file=.*not valid YAML"):
        params_files.load_schema_values(CONTROLLER, str(broken))


def test_duplicate_names_rejected():
    with pytest.raises(ValueError, match="duplicate"):
        Schema("n", [Param("a", 1.0, ""), Param("a", 2.0, "")], lambda v: v)
