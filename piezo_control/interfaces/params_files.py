"""ROS params files read as rcl reads them, in plain Python (no rclpy): the one matcher of a
file's node keys against a fully qualified node name (``/**`` any number of tokens, ``/*``
exactly one, a leading ``/`` implied, the nested form too), used by the nodes' start-up checks
and by the in-process simulator and graph runner, so all give a node the same values
(:func:`schema_values`: what a node of a schema starts with). ``ros_arguments`` finds the params
files and ``-p`` names of a command line. A section *names* a node when its key ends in that
node's name; a section that reaches it through a trailing ``*``/``**`` is a wildcard section
(shared by every node it matches): a name its schema lacks is refused from the first, ignored
from the second.
"""

from __future__ import annotations

from typing import Any, Iterator, Mapping, Sequence

import yaml

from piezo_control.core.rules import ParamError

# rclpy's own parameters (and its QoS-override namespace) are no schema's business.
ROS_OWN_PARAMETERS = ("use_sim_time", "start_type_description_service")
ROS_OWN_PREFIXES = ("qos_overrides.",)


class ParamsFileError(ValueError):
    """A params file that cannot be read, or whose sections are not ``ros__parameters`` maps."""


def is_ros_own(name: str) -> bool:
    """True for rclpy's own parameters, which no schema declares."""
    return name in ROS_OWN_PARAMETERS or name.startswith(ROS_OWN_PREFIXES)


def ros_arguments(argv: Sequence[str]) -> tuple:
    """``(params files, names given with -p)`` of a command line, in order."""
    files: list = []
    names: set = set()
    inside = False
    it = iter(argv)
    for tok in it:
        if tok == "--ros-args":
            inside = True
        elif tok == "--":
            inside = False
        elif inside and tok == "--params-file":
            path = next(it, None)
            if path:
                files.append(path)
        elif inside and tok in ("-p", "--param"):
            rule = next(it, "")
            # name:=value, or node:name:=value (a rule for one node of a process)
            names.add(rule.split(":=", 1)[0].rsplit(":", 1)[-1])
    return files, names


def _tokens(name: str) -> list:
    return [t for t in name.split("/") if t]


def node_key_matches(key: str, fqn: str) -> bool:
    """Whether the params-file node key ``key`` applies to the node ``fqn`` (rcl's rule)."""
    def match(pat, name):
        if not pat:
            return not name
        if pat[0] == "**":
            return any(match(pat[1:], name[i:]) for i in range(len(name) + 1))
        return bool(name) and pat[0] in ("*", name[0]) and match(pat[1:], name[1:])
    return match(_tokens(key), _tokens(fqn))


def names_the_node(key: str, fqn: str) -> bool:
    """Whether a matching key addresses the node by its name (not by a trailing wildcard)."""
    tokens, name = _tokens(key), _tokens(fqn)
    return bool(tokens) and bool(name) and tokens[-1] == name[-1]


def sections(doc: Any, prefix: str = "") -> Iterator[tuple]:
    """``(node key, ros__parameters mapping)`` of a params-file document (nested form too)."""
    if not isinstance(doc, Mapping):
        return
    for key, value in doc.items():
        if not isinstance(value, Mapping):
            continue
        path = f"{prefix}/{str(key).strip('/')}"
        params = value.get("ros__parameters")
        if "ros__parameters" in value:
            if params is not None and not isinstance(params, Mapping):
                raise ParamsFileError(f"{path}: 'ros__parameters' must be a mapping")
            yield path, params or {}
        yield from sections({k: v for k, v in value.items() if k != "ros__parameters"}, path)


def flatten(params: Mapping, prefix: str = "") -> Iterator[tuple]:
    """``(dotted name, value)`` of a ``ros__parameters`` mapping (nested names joined by dots)."""
    for k, v in params.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            yield from flatten(v, name + ".")
        else:
            yield name, v


# libyaml's parser where PyYAML has it (the same YAML 1.1 types: the resolver is PyYAML's own,
# and a broken file is parsed again by the Python parser, for its message); every node start
# reads its params files, and the Python parser takes ~30 ms of CPU for config/paper.yaml
_FAST_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _load(text: str) -> Any:
    try:
        return yaml.load(text, Loader=_FAST_LOADER)
    except yaml.YAMLError:
        return yaml.safe_load(text)


def read(path: str) -> Any:
    """A params file's YAML document; :class:`ParamsFileError` if it cannot be read."""
    try:
        with open(path, encoding="utf-8") as fh:
            return _load(fh.read()) or {}
    except OSError as exc:
        raise ParamsFileError(f"{path}: cannot be read ({exc.strerror})") from exc
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise ParamsFileError(f"{path}: is not valid YAML ({exc})") from exc


def node_values(documents: Sequence[Any], fqn: str) -> dict:
    """Name -> ``(value, named)`` the documents give the node ``fqn``: later documents and
    later sections win, as the user means them to; ``named`` tells whether the winning
    section names the node (see :func:`names_the_node`). rclpy's own names are left out."""
    out: dict = {}
    for doc in documents:
        for key, params in sections(doc):
            if node_key_matches(key, fqn):
                named = names_the_node(key, fqn)
                for name, value in flatten(params):
                    if not is_ros_own(name):
                        out[name] = (value, named or out.get(name, (None, False))[1])
    return out


def file_values(files: Sequence[str], fqn: str) -> dict:
    """:func:`node_values` of params files; a file that cannot be read is skipped (rcl read it,
    or the start failed already)."""
    docs = []
    for path in files:
        try:
            docs.append(read(path))
        except ParamsFileError:
            continue
    try:
        return node_values(docs, fqn)
    except ParamsFileError:
        return {}


def yaml_number(kind: str, value: Any) -> Any:
    """PyYAML reads ``1e-6`` (no dot) as a string where rcl reads a number: take it as one."""
    if isinstance(value, str) and kind in ("int", "float", "float[]"):
        try:
            return int(value) if kind == "int" else float(value)
        except ValueError:
            return value
    if isinstance(value, list) and kind == "float[]":
        return [yaml_number("float", v) for v in value]
    return value


def node_fqn(namespace: str, node_name: str) -> str:
    """The fully qualified name of ``node_name`` in ``namespace`` (``""`` or ``/`` = root)."""
    return "/" + "/".join(t for t in (*_tokens(namespace), node_name) if t)


def node_params(schema, documents: Sequence[Any], fqn: str | None = None) -> dict:
    """Name -> value the documents give the node of ``schema`` named ``fqn`` (default: its
    name at the root), not yet validated, as the node takes them: numbers as rcl reads them,
    and a name the schema lacks kept only from a section that names the node (so that
    validating refuses it) and dropped from a wildcard section (the node warns about it)."""
    given = node_values(documents, fqn or node_fqn("", schema.node_name))
    return {name: yaml_number(schema.param_of(name).kind, value) if name in schema else value
            for name, (value, named) in given.items() if named or name in schema}


def schema_values(schema, documents: Sequence[Any], fqn: str | None = None) -> dict:
    """The full, validated values the node of ``schema`` named ``fqn`` starts with from the
    documents (:func:`node_params` over the schema's defaults); ``ParamError`` if refused."""
    return schema.validate(node_params(schema, documents, fqn))


def load_schema_values(schema, path: str, namespace: str = "") -> dict:
    """:func:`schema_values` of one params file for the schema's node in ``namespace``; a file
    that cannot be read is a ``ParamError`` on ``params_file``."""
    try:
        doc = read(path)
        return schema_values(schema, [doc], node_fqn(namespace, schema.node_name))
    except ParamsFileError as exc:
        raise ParamError("params_file", path, str(exc).removeprefix(f"{path}: ")) from None
