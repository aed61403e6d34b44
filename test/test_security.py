"""Who may move the stage: ``config/sros2/policy.xml`` against the package's nodes as they run.

The processes are started as a deployment starts them (the graph runner's command lines,
identify and the XYZ planner as their docs run them), each in its enclave (``--enclave``, from
``names.ENCLAVES``; security itself is off: these Fast DDS wheels are built without DDS
Security, which the last test pins), lockstep and real time, over topics and with the loop in
the controller's process, in the root namespace and in an axis namespace. Every node's
publishers, subscriptions, service servers and clients are read from the ROS graph with the
enclave its process reports, and each becomes the DDS topic SROS2's permissions template names
(``rt<topic>``; ``rq<service>Request`` and ``rr<service>Reply``). The policy, expanded (XInclude,
as ``ros2 security create_permission`` expands it) and resolved as that template does (``ns``,
``node``, ``~/``, relative names; ``ros_discovery_info`` added as ``create_permission`` adds it
for Fast DDS), must grant each enclave exactly those: every endpoint granted, every grant used,
and among all the names seen none granted to an enclave whose nodes do not use it. The
operator's and the monitor's enclaves (the ros2 command line's) are checked by their rule against
what the nodes serve and publish. A renamed topic or service fails: the parametrised cases run a
node remapped and show the check refusing it. The policy's form is checked against SROS2's
policy schema as its design article ("ROS 2 Access Control Policies") states it, and with the
``sros2`` package's own loader (schema validation) and template where it is installed (it is not
on the package index: a ROS 2 Jazzy install has it).
"""

from __future__ import annotations

import fnmatch
import importlib.metadata
import os
import re
import signal
import time

import pytest

etree = pytest.importorskip("lxml.etree")
pytest.importorskip("rclpy")

from conftest import ROOT, Probe, allocate_domain, node_env  # noqa: E402
from piezo_control.interfaces import names  # noqa: E402
from piezo_sim.graph import runner  # noqa: E402
from piezo_sim.graph.children import Child  # noqa: E402
from piezo_sim.graph.commands import Axis, node_command  # noqa: E402

POLICY = os.path.join(ROOT, "config", "sros2", "policy.xml")
CONFIG = os.path.join(ROOT, "config", "paper.yaml")
DOC = os.path.join(ROOT, "doc", "security.md")
ROLES = (names.OPERATOR_ENCLAVE, names.MONITOR_ENCLAVE)
# rclpy's services that change nothing: what the monitor may call
READ_ONLY = ("describe_parameters", "get_parameter_types", "get_parameters", "list_parameters",
             "get_type_description")
XML_BASE = "{http://www.w3.org/XML/1998/namespace}base"
AXIS = "x"                      # the axis namespace of the runs
STEPS = 200                     # a lockstep run's samples: done in well under a second
STABLE_POLLS = 4                # the graph unchanged over this many polls ...
POLL_S = 0.5                    # ... this far apart: every endpoint discovered


# --- the policy, as SROS2 reads it -------------------------------------------------------------

def load_policy(path: str = POLICY):
    """The policy with its XIncludes expanded (sros2.policy.load_policy does the same)."""
    tree = etree.parse(path)
    tree.xinclude()
    return tree


# rule element -> (its entries, the permissions it may carry)
RULES = {"topics": ("topic", ("publish", "subscribe")),
         "services": ("service", ("request", "reply")),
         "actions": ("action", ("call", "execute"))}


def _elements(e) -> list:
    return [c for c in e if isinstance(c.tag, str)]     # not comments


def structure_problems(tree) -> list:
    """What in ``tree`` the SROS2 policy schema (version 0.2.0) refuses, one line each: the
    tags, their nesting and order, the required and the allowed attributes, ALLOW/DENY; and two
    rules of this package: every rule grants something, a name is one token."""
    problems = []

    def where(e) -> str:
        return f"line {e.sourceline}: <{e.tag}>"

    def attributes(e, required=(), optional=()):
        for a in required:
            if not e.get(a):
                problems.append(f"{where(e)} has no {a}")
        for a in e.attrib:
            if a not in required and a not in optional and a != XML_BASE:
                problems.append(f"{where(e)} has an attribute the schema does not know: {a}")

    root = tree.getroot()
    if root.tag != "policy":
        return [f"the root is <{root.tag}>, not <policy>"]
    attributes(root, ("version",))
    if root.get("version") != "0.2.0":
        problems.append(f"policy version {root.get('version')!r}, the schema's is '0.2.0'")
    if [c.tag for c in _elements(root)] != ["enclaves"]:
        problems.append("<policy> must hold exactly one <enclaves>")
    paths = []
    for enclaves in _elements(root)[:1]:
        if not _elements(enclaves):
            problems.append("<enclaves> is empty")
        for enclave in _elements(enclaves):
            if enclave.tag != "enclave":
                problems.append(f"{where(enclave)} in <enclaves>")
                continue
            attributes(enclave, ("path",))
            paths.append(enclave.get("path"))
            if not _elements(enclave):
                problems.append(f"{where(enclave)} {enclave.get('path')} has no <profiles>")
            for profiles in _elements(enclave):
                if profiles.tag != "profiles":
                    problems.append(f"{where(profiles)} in <enclave>")
                    continue
                attributes(profiles, (), ("type",))
                tags = [c.tag for c in _elements(profiles)]
                head = tags[:-1] if tags[-1:] == ["metadata"] else tags
                if not head or set(head) != {"profile"}:
                    problems.append(f"{where(profiles)}: one or more <profile>, then at most one "
                                    f"<metadata>, not {tags}")
                for profile in _elements(profiles):
                    if profile.tag == "profile":
                        problems += _profile_problems(profile, where, attributes)
    problems += [f"enclave {p} appears twice" for p in sorted({p for p in paths
                                                               if paths.count(p) > 1})]
    return problems


def _profile_problems(profile, where, attributes) -> list:
    problems = []
    attributes(profile, ("ns", "node"))
    for rule in _elements(profile):
        if rule.tag not in RULES:
            problems.append(f"{where(rule)} in <profile> (topics, services or actions only)")
            continue
        entry, permissions = RULES[rule.tag]
        attributes(rule, (), permissions)
        given = [p for p in permissions if rule.get(p) is not None]
        if not given:
            problems.append(f"{where(rule)} grants nothing (no {' or '.join(permissions)})")
        problems += [f"{where(rule)} {p}={rule.get(p)!r}: ALLOW or DENY" for p in given
                     if rule.get(p) not in ("ALLOW", "DENY")]
        if not _elements(rule):
            problems.append(f"{where(rule)} is empty")
        for e in _elements(rule):
            if e.tag != entry:
                problems.append(f"{where(e)} in <{rule.tag}>")
            elif not e.text or e.text != e.text.strip() or len(e.text.split()) != 1:
                problems.append(f"{where(e)} {e.text!r} is not one name")
    return problems


def resolve(name: str, ns: str, node: str) -> str:
    """A policy name as SROS2's permissions template resolves it in a profile ``ns``/``node``:
    absolute as it is, ``~name`` under the node, a relative name under the namespace."""
    if name.startswith("/"):
        return name
    ns = ns if ns.endswith("/") else ns + "/"
    return ns + node + name[1:] if name.startswith("~") else ns + name


def dds_topics(kind: str, permission: str, fqn: str) -> list:
    """(DDS permission, DDS topic) pairs of one policy permission on ``fqn``, as the template
    writes them: a topic is ``rt<name>``, a service a request and a reply topic."""
    req, rep = f"rq{fqn}Request", f"rr{fqn}Reply"
    return {("topics", "publish"): [("publish", "rt" + fqn)],
            ("topics", "subscribe"): [("subscribe", "rt" + fqn)],
            ("services", "request"): [("publish", req), ("subscribe", rep)],
            ("services", "reply"): [("publish", rep), ("subscribe", req)]}[(kind, permission)]


class Grant:
    """One enclave's DDS permissions: fnmatch patterns allowed and denied per DDS permission
    (publish, subscribe); a deny wins, as the template puts deny rules first."""

    def __init__(self):
        self.allow = {"publish": set(), "subscribe": set()}
        self.deny = {"publish": set(), "subscribe": set()}

    def allows(self, action: str, topic: str) -> bool:
        # Fast DDS matches with fnmatch(pattern, name, FNM_NOESCAPE): '*' also spans '/'
        if any(fnmatch.fnmatchcase(topic, p) for p in self.deny[action]):
            return False
        return any(fnmatch.fnmatchcase(topic, p) for p in self.allow[action])

    def pairs(self) -> set:
        return {(a, p) for a, patterns in self.allow.items() for p in patterns}


def grants(tree) -> dict:
    """enclave path -> :class:`Grant` of the (expanded) policy ``tree``."""
    out = {}
    for enclave in tree.getroot().iterfind("enclaves/enclave"):
        g = out.setdefault(enclave.get("path"), Grant())
        for profile in enclave.iterfind("profiles/profile"):
            ns, node = profile.get("ns"), profile.get("node")
            for rule in _elements(profile):
                entry, permissions = RULES[rule.tag]
                if rule.tag == "actions":
                    raise AssertionError("the package has no actions: the policy grants none")
                for permission in permissions:
                    qualifier = rule.get(permission)
                    if qualifier is None:
                        continue
                    into = g.allow if qualifier == "ALLOW" else g.deny
                    for e in rule.iterfind(entry):
                        for action, topic in dds_topics(rule.tag, permission,
                                                        resolve(e.text, ns, node)):
                            into[action].add(topic)
        # what create_permission adds to every grant for rmw_fastrtps_cpp (the graph's own
        # topic, no ROS name)
        for action in g.allow:
            g.allow[action].add("ros_discovery_info")
    return out


# --- the nodes, as the ROS graph shows them ----------------------------------------------------

def endpoint_topics(publishers=(), subscriptions=(), servers=(), clients=()) -> set:
    """The (DDS permission, DDS topic) pairs a node's endpoints need (ROS 2's name mangling:
    the rmw's, which SROS2's template follows)."""
    out = {("publish", "rt" + t) for t in publishers}
    out |= {("subscribe", "rt" + t) for t in subscriptions}
    for s in servers:
        out |= {("subscribe", f"rq{s}Request"), ("publish", f"rr{s}Reply")}
    for s in clients:
        out |= {("publish", f"rq{s}Request"), ("subscribe", f"rr{s}Reply")}
    return out


def graph_snapshot(node, skip=(), hidden=False) -> dict:
    """(enclave, node's full name) -> the DDS (permission, topic) pairs of its endpoints, for
    every node on the graph but ``skip`` and, unless ``hidden``, the hidden ones (``_name``: a
    ros2 daemon another test left in the domain); None while a node leaves between queries."""
    from rclpy.node import NodeNameNonExistentError
    out = {}
    try:
        for name, ns, enclave in node.get_node_names_and_namespaces_with_enclaves():
            if name in skip or (name.startswith("_") and not hidden):
                continue
            out[(enclave, ns.rstrip("/") + "/" + name)] = endpoint_topics(*(
                [t for t, _ in query(name, ns)] for query in (
                    node.get_publisher_names_and_types_by_node,
                    node.get_subscriber_names_and_types_by_node,
                    node.get_service_names_and_types_by_node,
                    node.get_client_names_and_types_by_node)))
    except NodeNameNonExistentError:
        return None
    return out


def read_graph(probe, enclaves, children=(), ready=(), timeout=120.0, skip=("test_probe",),
               hidden=False, nodes=()):
    """The graph (:func:`graph_snapshot`) once every enclave of ``enclaves`` and every node of
    ``nodes`` (full names) is on it, every latched Bool of ``ready`` (a recorder's ``~/ready``)
    is true and nothing has changed for :data:`STABLE_POLLS` polls."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Bool
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    done = set()
    subs = [probe.node.create_subscription(Bool, t, lambda m, t=t: m.data and done.add(t),
                                           latched) for t in ready]
    end = time.monotonic() + timeout
    last, same = None, 0
    try:
        while True:
            probe.spin_for(POLL_S)
            for ch in children:
                assert ch.alive(), f"{ch.name} exited early:\n{ch.stderr()[-2000:]}"
            snap = graph_snapshot(probe.node, skip, hidden)
            complete = snap is not None and set(enclaves) <= {e for e, _ in snap} and (
                done >= set(ready)) and set(nodes) <= {n for _, n in snap}
            same = same + 1 if complete and snap == last else 0
            last = snap
            if same >= STABLE_POLLS:
                return snap
            assert time.monotonic() < end, (
                f"the graph did not settle in {timeout:g} s: enclaves {sorted(enclaves)}, "
                f"ready {sorted(done)} of {sorted(ready)}, nodes {sorted(nodes)}, "
                f"last {sorted(snap or {})}")
    finally:
        for s in subs:
            probe.node.destroy_subscription(s)


def executables() -> dict:
    """module -> executable name, from the package's entry points (setup.py)."""
    dist = importlib.metadata.distribution("piezo_control")
    return {ep.value.split(":")[0]: ep.name for ep in dist.entry_points
            if ep.group == "console_scripts"}


EXECUTABLE_OF = executables()


def enclave_of(module: str) -> str:
    return names.ENCLAVES[EXECUTABLE_OF[module]]


def enclaved(cmd: list) -> list:
    """``cmd`` (``python -m MODULE ...``) started in its executable's enclave."""
    cmd = list(cmd) + ([] if "--ros-args" in cmd else ["--ros-args"])
    return cmd + ["--enclave", enclave_of(cmd[2])]


class EnclavedChild(Child):
    """The graph runner's :class:`Child`, in its executable's enclave."""

    def __init__(self, name, cmd, env, log_dir, cwd=None):
        super().__init__(name, enclaved(cmd), env, log_dir, cwd)


IDENTIFY_MOD = "piezo_control.nodes.identify"
PLANNER_MOD = "piezo_control.examples.planner"


def identify(ns: str, driver: bool, log_dir: str) -> list:
    """identify as doc/identification.md runs it: over the topics in lockstep (here with no
    stage: it waits), or through the sim stage driver in real time (an excitation long enough
    to outlast the reading)."""
    out = os.path.join(log_dir, f"identify{ns.replace('/', '_')}_{int(driver)}")
    if driver:
        return node_command(IDENTIFY_MOD, [CONFIG], ns, False,
                            {"stage_driver": "sim", "chirp_s": 100.0, "output": out})
    return node_command(IDENTIFY_MOD, [], ns, True, {"output": out})


def planner(ns: str, own_axis: bool) -> list:
    """The XYZ planner as examples.xyz runs it (its default topics, one per axis) or sending to
    its own namespace's ``setpoint``; with no controller there it waits."""
    return node_command(PLANNER_MOD, [], ns, False,
                        {"topics": f"[{names.SETPOINT}]"} if own_axis else {})


def axis_runs(kind: str, namespaces, log_dir: str, env: dict) -> list:
    """The graph runner's processes of each axis (``python -m piezo_sim.graph`` with
    ``--record``; ``kind``: lockstep, realtime, loop = ``--realtime`` with the loop in the
    controller's process, composed = ``--composed`` lockstep)."""
    children = []
    lockstep = kind in ("lockstep", "composed")
    for ns in namespaces:
        children += runner._start_axis(Axis(ns), CONFIG, log_dir, env, lockstep, STEPS,
                                       os.path.join(log_dir, "bags"), len(namespaces),
                                       kind == "composed", kind == "loop")
    return children


# Each run: processes started together in a domain of their own, read once settled, stopped.
# Lockstep runs end their STEPS and then idle; the real-time ones run while they are read.
RUNS = {
    "lockstep": lambda log, env: axis_runs("lockstep", ("", AXIS), log, env),
    "realtime": lambda log, env: axis_runs("realtime", ("",), log, env),
    "loop": lambda log, env: axis_runs("loop", ("", AXIS), log, env),
    "composed": lambda log, env: axis_runs("composed", ("", AXIS), log, env),
    "identify, planners": lambda log, env: [
        EnclavedChild(name, cmd, env, log, ROOT) for name, cmd in (
            ("identify", identify("", False, log)),
            ("x_identify_driver", identify("/" + AXIS, True, log)),
            ("planner", planner("", own_axis=False)),
            ("x_planner", planner("/" + AXIS, own_axis=True)))],
    "identify driver, planner": lambda log, env: [
        EnclavedChild(name, cmd, env, log, ROOT) for name, cmd in (
            ("identify_driver", identify("", True, log)),
            ("x_identify", identify("/" + AXIS, False, log)),
            ("planner", planner("", own_axis=True)))],
}


# nodes a run must show before it is read: identify through a stage driver starts the stage's
# parameter node (piezo_plant) beside its own, later than the others on a loaded machine
SLOW_NODES = {"identify, planners": ("/" + AXIS + "/piezo_plant",),
              "identify driver, planner": ("/piezo_plant",)}


def run_and_read(start, log_dir, what: str) -> dict:
    """Start a run in a fresh domain, read its graph, stop it: the graph snapshot."""
    domain = allocate_domain()
    env = node_env(domain)
    probe = Probe(domain)
    children = []
    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(runner, "Child", EnclavedChild)
            children = start(str(log_dir), env)
        enclaves = {enclave_of(ch.cmd[2]) for ch in children}
        ready = [names.node_topic(ch.name.rsplit("/", 1)[0], names.RECORDER, names.READY)
                 for ch in children if ch.name.endswith("/" + names.RECORDER)]
        return read_graph(probe, enclaves, children, ready, nodes=SLOW_NODES.get(what, ()))
    except AssertionError as exc:
        raise AssertionError(f"run {what!r}: {exc}") from None
    finally:
        for ch in children:
            ch.send_signal(signal.SIGINT)
        for ch in children:
            ch.wait()
        probe.close()


def by_enclave(snapshots) -> dict:
    """enclave -> the union of its nodes' (permission, topic) pairs over ``snapshots``."""
    out = {}
    for snap in snapshots:
        for (enclave, _), pairs in snap.items():
            out.setdefault(enclave, set()).update(pairs)
    return out


@pytest.fixture(scope="module")
def observed(tmp_path_factory) -> dict:
    """{"runs": run -> snapshot, "enclaves": enclave -> pairs} of every run of :data:`RUNS`, and
    a ros2 command line node's name and pairs ("cli_node", "cli"). Made once per test session:
    under pytest-xdist the first worker to need it reads the graphs (a minute of runs) and the
    others wait for its pickle, as pytest-xdist's docs share a session fixture."""
    import fcntl
    import pickle
    shared = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        shared = shared.parent                         # this session's, every worker's
    with open(shared / "security_observed.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        cache = shared / "security_observed.pickle"
        if cache.exists():
            with open(cache, "rb") as fh:
                return pickle.load(fh)
        out = _observe(tmp_path_factory)
        with open(cache, "wb") as fh:
            pickle.dump(out, fh)
        return out


def _observe(tmp_path_factory) -> dict:
    runs = {}
    for what, start in RUNS.items():
        t0 = time.monotonic()
        runs[what] = run_and_read(start, tmp_path_factory.mktemp("security"), what)
        print(f"run {what!r}: {len(runs[what])} nodes, read in {time.monotonic() - t0:.1f} s")
    cli_node, cli = cli_node_topics()
    return {"runs": runs, "enclaves": by_enclave(runs.values()), "cli": cli, "cli_node": cli_node}


def cli_node_topics() -> tuple:
    """The full name and the endpoints of a node made as the ros2 command line makes its own
    (ros2cli's DirectNode: a hidden name, no parameter services), read from the graph."""
    domain = allocate_domain()
    probe = Probe(domain)
    try:
        cli = probe.rclpy.create_node(f"_ros2cli_{os.getpid()}", context=probe.context,
                                      start_parameter_services=False)
        name = "/" + cli.get_name()
        try:
            snap = read_graph(probe, {"/"}, hidden=True)
        finally:
            cli.destroy_node()
        return name, snap[("/", name)]
    finally:
        probe.close()


# --- the checks ------------------------------------------------------------------------------

def missing(policy: dict, enclaves: dict) -> list:
    """(enclave, permission, topic) a node uses and its enclave is not granted."""
    out = []
    for enclave, pairs in sorted(enclaves.items()):
        g = policy.get(enclave)
        out += [(enclave, a, t) for a, t in sorted(pairs) if g is None or not g.allows(a, t)]
    return out


def unused(policy: dict, enclaves: dict, exempt=ROLES) -> list:
    """(enclave, permission, pattern) granted that no node of the enclave uses."""
    out = []
    for enclave, g in sorted(policy.items()):
        if enclave in exempt:
            continue
        pairs = enclaves.get(enclave, set())
        out += [(enclave, a, p) for a, p in sorted(g.pairs()) if p != "ros_discovery_info"
                and not any(a == b and fnmatch.fnmatchcase(t, p) for b, t in pairs)]
    return out


def universe(enclaves: dict, extra=()) -> set:
    """Every DDS topic seen, with both permissions."""
    topics = {t for pairs in enclaves.values() for _, t in pairs} | {t for _, t in extra}
    return {(a, t) for t in topics for a in ("publish", "subscribe")}


def in_run_namespaces(seen: set, runs: dict, extra_nodes=()) -> set:
    """The pairs of ``seen`` whose topic is in a namespace a node of ``runs`` (or
    ``extra_nodes``) ran in: the XYZ planner's topics in other axes' namespaces
    (``/y/setpoint``) are left out, the namespace patterns of the policy (``/*/setpoint``)
    being meant to grant them."""
    nodes = {fqn for snap in runs.values() for _, fqn in snap} | set(extra_nodes)
    spaces = {fqn.rsplit("/", 1)[0] for fqn in nodes} - {""}
    roots = {fqn for fqn in nodes if fqn.count("/") == 1}

    def inside(t: str) -> bool:
        head = "/" + t[2:].split("/")[1] if t[2:].count("/") > 1 else None
        return head is None or head in spaces or head in roots
    return {(a, t) for a, t in seen if inside(t)}


def granted_within(g: Grant, names_seen: set) -> set:
    return {(a, t) for a, t in names_seen if g.allows(a, t)}


def served(enclaves: dict) -> set:
    """The services the nodes serve (full names)."""
    return {t[2:-len("Request")] for pairs in enclaves.values() for a, t in pairs
            if a == "subscribe" and t.startswith("rq") and t.endswith("Request")}


def role_expected(enclaves: dict, cli: set, may_call) -> set:
    """What an operator or monitor enclave should be granted among the names seen: its ros2
    command line node's own endpoints, every topic the nodes publish, to read, and the services
    ``may_call(service)`` admits, to call."""
    published = {t for pairs in enclaves.values() for a, t in pairs
                 if a == "publish" and t.startswith("rt")}
    calls = [s for s in served(dict(enclaves, cli=cli)) if may_call(s)]
    return set(cli) | endpoint_topics(subscriptions=[t[2:] for t in published], clients=calls)


@pytest.fixture(scope="module")
def policy() -> dict:
    return grants(load_policy())


def test_the_policy_has_the_form_of_sros2s_schema():
    tree = load_policy()
    assert structure_problems(tree) == []
    # and the checker sees what the schema refuses
    bad = etree.fromstring(
        '<policy version="0.1.0"><enclaves><enclave path="/a"><profiles>'
        '<profile ns="/"><topics publish="YES"><topic>a b</topic></topics><nodes/></profile>'
        '</profiles></enclave><enclave path="/a"><profiles/></enclave></enclaves></policy>')
    found = "\n".join(structure_problems(bad.getroottree()))
    for says in ("version '0.1.0'", "has no node", "publish='YES'", "'a b' is not one name",
                 "<nodes> in <profile>", "not []", "enclave /a appears twice"):
        assert says in found, (says, found)


def test_the_policys_enclaves_are_the_executables_and_the_two_roles(policy):
    assert sorted(policy) == sorted(set(names.ENCLAVES.values()) | set(ROLES))
    # every executable named there exists, so a renamed one fails here
    assert set(names.ENCLAVES) <= set(EXECUTABLE_OF.values())


def test_sros2_loads_the_policy_and_its_template_grants_the_same():
    pol = pytest.importorskip(
        "sros2.policy", reason="sros2 is not installed (not on the package index; a ROS 2 "
        "Jazzy install has it: ros-jazzy-sros2)")
    import pathlib
    from sros2.api import _policy
    tree = pol.load_policy(pathlib.Path(POLICY))           # XInclude, then the policy schema
    xsl = etree.XSLT(etree.parse(str(pol.get_transport_template("dds", "permissions.xsl"))))
    ours = grants(load_policy())
    for path, g in ours.items():
        doc = xsl(_policy.get_policy_from_tree(path, tree),
                  allow_ros_discovery_topic=etree.XSLT.strparam("1"))
        theirs = {(rule.tag, action.tag, t.text) for rule in doc.iterfind(
            "permissions/grant/*") if rule.tag in ("allow_rule", "deny_rule")
            for action in rule if action.tag in ("publish", "subscribe")
            for t in action.iterfind("topics/topic")}
        assert theirs == {("allow_rule", a, p) for a, p in g.pairs()} | {
            ("deny_rule", a, p) for a, ps in g.deny.items() for p in ps}, path


def test_every_endpoint_of_every_node_is_granted_to_its_enclave(policy, observed):
    # every node ran in an enclave of the policy ...
    for what, snap in observed["runs"].items():
        strays = sorted(n for (e, n) in snap if e not in policy)
        assert not strays, f"run {what!r}: nodes outside the policy's enclaves: {strays}"
    # ... and each of its endpoints is granted there
    assert missing(policy, observed["enclaves"]) == []


def test_every_grant_is_used_by_a_node_of_its_enclave(policy, observed):
    assert unused(policy, observed["enclaves"]) == []


def test_no_enclave_is_granted_a_name_its_nodes_do_not_use(policy, observed):
    seen = in_run_namespaces(universe(observed["enclaves"]), observed["runs"])
    assert len(seen) > 200
    for enclave, pairs in observed["enclaves"].items():
        extra = granted_within(policy[enclave], seen) - pairs
        assert not extra, (enclave, sorted(extra))


@pytest.mark.parametrize("role", ROLES)
def test_the_operator_acts_and_reads_and_the_monitor_only_reads(policy, observed, role):
    enclaves, cli = observed["enclaves"], observed["cli"]
    if role == names.OPERATOR_ENCLAVE:
        may_call = bool                                           # every service served
    else:
        def may_call(service):
            return service.rsplit("/", 1)[1] in READ_ONLY
    seen = in_run_namespaces(universe(enclaves, cli), observed["runs"], [observed["cli_node"]])
    assert granted_within(policy[role], seen) == role_expected(enclaves, cli, may_call) & seen


def who(policy: dict, action: str, topic: str) -> set:
    return {e for e, g in policy.items() if g.allows(action, topic)}


@pytest.mark.parametrize("ns", ["", "/" + AXIS, "/stage/y"])
def test_who_may_move_the_stage(policy, ns):
    loop, controller = names.ENCLAVES[names.COMPOSED], names.ENCLAVES[names.CONTROLLER]
    identify_, planner_ = names.ENCLAVES["identify"], names.ENCLAVES["xyz_planner"]
    trajectory = names.ENCLAVES[names.TRAJECTORY]
    rt = "rt" + names.topic(ns, names.SETPOINT)
    assert who(policy, "publish", rt) == {trajectory, planner_, identify_, loop}
    rt = "rt" + names.topic(ns, names.VOLTAGE)
    assert who(policy, "publish", rt) == {controller, identify_, loop}
    for service in (names.ENABLE, names.RESET, "set_parameters", "set_parameters_atomically"):
        fqn = names.node_topic(ns, names.CONTROLLER, service)
        assert who(policy, "publish", f"rq{fqn}Request") == {names.OPERATOR_ENCLAVE}, service
    fqn = names.node_topic(ns, names.TRAJECTORY, names.RESTART)
    assert who(policy, "publish", f"rq{fqn}Request") == {names.OPERATOR_ENCLAVE}
    fqn = names.node_topic(ns, names.CONTROLLER, "get_parameters")
    assert who(policy, "publish", f"rq{fqn}Request") == set(ROLES)
    # the recorder and the monitor only read: they publish nothing but their own status
    for enclave in (names.ENCLAVES[names.RECORDER], names.MONITOR_ENCLAVE):
        published = {p for a, p in policy[enclave].pairs() if a == "publish"}
        assert not {p for p in published if p.startswith("rq") and not p.endswith(
            tuple(f"/{s}Request" for s in READ_ONLY))}, enclave
        assert {p for p in published if p.startswith("rt")} <= {
            "rt/rosout", "rt/parameter_events", "rt/diagnostics",
            "rt" + names.node_topic("", names.RECORDER, names.READY),
            "rt" + names.node_topic("", names.RECORDER, names.RECORDED_COUNTS),
            "rt/*" + names.node_topic("", names.RECORDER, names.READY),
            "rt/*" + names.node_topic("", names.RECORDER, names.RECORDED_COUNTS)}, enclave


# --- a renamed topic or service fails ------------------------------------------------------

RENAMES = [   # (module, name as the node has it, the new name), each a real remap of the node
    ("piezo_control.nodes.trajectory", names.SETPOINT, "goal"),
    ("piezo_sim.nodes.plant", names.VOLTAGE, "command"),
    ("piezo_control.nodes.controller", names.private(names.ENABLE), "~/arm"),
    ("piezo_control.nodes.controller", names.private(names.STATE), "~/terms"),
]


def renamed(pairs: set, old: str, new: str) -> set:
    """``pairs`` as a node whose ``old`` (last part of a name) were called ``new`` has them."""
    pattern = re.compile(rf"^(r[tqr].*/){re.escape(old)}(Request|Reply)?$")
    return {(a, pattern.sub(rf"\g<1>{new}\g<2>", t)) for a, t in pairs}


@pytest.mark.parametrize("module, old, new", RENAMES,
                         ids=[f"{m.rsplit('.', 1)[1]}:{o}->{n}" for m, o, n in RENAMES])
def test_a_renamed_topic_or_service_is_refused(policy, observed, tmp_path, module, old, new):
    enclave = enclave_of(module)
    cmd = node_command(module, [CONFIG], "", False, {}, [(old, new)])
    snap = run_and_read(lambda log, env: [EnclavedChild("node", cmd, env, log, ROOT)],
                        tmp_path, f"{module} -r {old}:={new}")
    pairs = by_enclave([snap])[enclave]
    leaf_old, leaf_new = old.split("/")[-1], new.split("/")[-1]
    moved = {(a, t) for a, t in pairs if re.search(rf"/{leaf_new}(Request|Reply)?$", t)}
    assert moved, f"the remap renamed nothing: {sorted(pairs)}"
    assert not any(re.search(rf"/{leaf_old}(Request|Reply)?$", t) for _, t in pairs)
    # the node's other endpoints are granted; the renamed ones are not
    assert {(a, t) for _, a, t in missing(policy, {enclave: pairs})} == moved
    # and were the code to rename it (every run of the enclave with the new name), the
    # policy's grant of the old name would be used by none
    everything = dict(observed["enclaves"])
    everything[enclave] = renamed(everything[enclave], leaf_old, leaf_new)
    stale = [(a, p) for e, a, p in unused(policy, everything) if e == enclave]
    assert stale and all(re.search(rf"/{leaf_old}(Request|Reply)?$", p) for _, p in stale)


def test_the_doc_lists_the_enclaves_of_the_code():
    text = open(DOC, encoding="utf-8").read()
    block = re.search(r"<!-- enclaves -->\n(.*?)<!-- /enclaves -->", text, re.S)
    assert block, "doc/security.md lost its table of enclaves"
    rows = dict(re.findall(r"^\| `([\w]+)` \| `(/[\w/]+)` \|", block.group(1), re.M))
    assert rows == names.ENCLAVES


# --- what these wheels can and cannot do ---------------------------------------------------

def test_these_wheels_cannot_enforce_the_policy(node_procs, tmp_path, monkeypatch):
    # With security enforced and an enclave's folder in place, rmw_fastrtps asks Fast DDS for
    # its security plugins, which these wheels are built without: the node refuses to start,
    # in one line. The day the wheels have them, this fails: the policy can then be enforced
    # and tested here.
    enclave = names.ENCLAVES[names.PLANT]
    folder = tmp_path / "keystore" / "enclaves" / enclave.strip("/")
    folder.mkdir(parents=True)
    for f in ("identity_ca.cert.pem", "cert.pem", "key.pem", "permissions_ca.cert.pem",
              "governance.p7s", "permissions.p7s"):        # the files rmw_fastrtps looks for
        (folder / f).write_text("not a certificate\n")
    monkeypatch.setenv("ROS_SECURITY_KEYSTORE", str(tmp_path / "keystore"))
    monkeypatch.setenv("ROS_SECURITY_ENABLE", "true")
    monkeypatch.setenv("ROS_SECURITY_STRATEGY", "Enforce")
    plant = node_procs("piezo_sim.nodes.plant", "--ros-args", "--enclave", enclave)
    assert plant.wait_exit(60) == 2
    err = [line for line in plant.stderr().splitlines() if "[INFO]" not in line]
    assert len(err) == 1 and "doesn't have the security libraries" in err[0], err
    assert err[0].startswith(f"{names.PLANT}: cannot create the node: "), err
    # a missing enclave is refused before that, by rcl
    other = node_procs("piezo_sim.nodes.plant", "--ros-args", "--enclave", "/nowhere")
    assert other.wait_exit(60) == 2
    assert "SECURITY ERROR" in other.stderr()


def test_the_launch_file_starts_each_process_in_its_enclave(monkeypatch):
    from test_graph import _launch_nodes
    for run in ({}, {"lockstep": "true", "composed": "true"}, {"stage_driver": "sim"}):
        for on in ("false", "true"):
            nodes = _launch_nodes(monkeypatch, enclaves=on, **run)
            assert nodes, run
            for n in nodes:
                assert n.get("ros_arguments") == (
                    ["--enclave", names.ENCLAVES[n["executable"]]] if on == "true" else None)
            if run.get("composed"):
                os.unlink(nodes[0]["parameters"][1])


def test_ros2_launch_with_enclaves_runs_each_node_in_its_enclave(colcon_workspace, ros_domain,
                                                                  ros_probe):
    import subprocess
    from conftest import NO_ROS2, ROS2
    if ROS2 is None:
        pytest.skip(NO_ROS2)
    p = subprocess.Popen([ROS2, "launch", "piezo_control", "closed_loop.launch.py",
                          "enclaves:=true", "namespace:=sec"],
                         env=colcon_workspace.ros_env(ros_domain), stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, start_new_session=True)
    expected = {(name, "/sec", names.ENCLAVES[name])
                for name in (names.PLANT, names.TRAJECTORY, names.CONTROLLER)}
    try:
        ros_probe.spin_until(lambda: expected <= set(
            ros_probe.node.get_node_names_and_namespaces_with_enclaves()), 60,
            "the launched nodes in their enclaves")
    finally:
        os.killpg(p.pid, signal.SIGINT)
        try:
            out = p.communicate(timeout=60)[0]
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            out = p.communicate()[0]
    assert p.returncode == 0 and "process has died" not in out, out
