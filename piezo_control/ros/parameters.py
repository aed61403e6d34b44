"""A node's parameters from its :class:`~piezo_control.core.params.Schema`, the single source
of truth: :class:`SchemaParameters` declares each with a ``ParameterDescriptor`` (type,
description, closed range, read-only), checks the start values with the schema and keeps later
changes validated (an on-set callback refuses a change with the reason, a post-set callback hands
an accepted one to the node). A bad start value, an unknown name from ``-p`` or from a params-file
section that names the node, or a value rcl dropped while merging params files raises
:class:`StartupError`, one line; an unknown name from a wildcard section (shared by other nodes)
is only warned about. It behaves the same whoever built the node: the command line is the one
of the node's context (see ``piezo_control.ros.process``), else ``sys.argv`` as for rclpy.
"""

from __future__ import annotations

import math
import sys
from typing import Any, Callable, Mapping, Sequence

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from rclpy.parameter import Parameter

from piezo_control.core.params import Param, ParamError, Schema
from piezo_control.interfaces.params_files import (file_values, is_ros_own, ros_arguments,
                                                   yaml_number)
from piezo_control.ros import compat

__all__ = ["StartupError", "SchemaParameters", "descriptor_for", "command_line", "help_text"]


class StartupError(Exception):
    """A node cannot start; ``str()`` is the one line printed after ``<node>: ``."""


def command_line(node) -> list:
    """The arguments the node's context was initialised with (``process.ArgvContext``), else
    ``sys.argv``, which ``rclpy.init()`` reads by default."""
    argv = getattr(node.context, "argv", None)
    return list(sys.argv if argv is None else argv)


_ROS_TYPE = {
    "bool": ParameterType.PARAMETER_BOOL,
    "int": ParameterType.PARAMETER_INTEGER,
    "float": ParameterType.PARAMETER_DOUBLE,
    "str": ParameterType.PARAMETER_STRING,
    "float[]": ParameterType.PARAMETER_DOUBLE_ARRAY,
    "str[]": ParameterType.PARAMETER_STRING_ARRAY,
}


def _finite(v) -> bool:
    return v is not None and math.isfinite(v)


def descriptor_for(p: Param) -> ParameterDescriptor:
    """The ROS descriptor of one schema parameter (type, description, range, read-only)."""
    rule = p.rule()
    text = p.description
    if p.unit:
        text += f" [{p.unit}]"
    if rule:
        text += f"; rule: {rule}"
    d = ParameterDescriptor(description=text, type=_ROS_TYPE[p.kind], read_only=p.read_only)
    if rule:
        d.additional_constraints = rule
    # ROS ranges are closed intervals on scalars; open or half-infinite bounds stay in the text
    # (and in the on-set validation).
    if _finite(p.low) and _finite(p.high) and not p.low_open and not p.high_open:
        if p.kind == "float":
            d.floating_point_range = [FloatingPointRange(
                from_value=float(p.low), to_value=float(p.high), step=0.0)]
        elif p.kind == "int":
            d.integer_range = [IntegerRange(from_value=int(p.low), to_value=int(p.high), step=1)]
    return d


def _ros_value(p: Param, value: Any) -> Any:
    """A normalised schema value as the Python value rclpy stores for the declared type."""
    if p.kind in ("float[]", "str[]"):
        return list(value)
    return value


def _from_ros(value: Any) -> Any:
    """A value received from rclpy (arrays arrive as ``array.array``) as plain Python."""
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return value.tolist()
    return value


class SchemaParameters:
    """Declares a schema's parameters on a node and keeps them validated.

    ``values`` is the current full, normalised set (tuples for arrays). ``apply(values,
    changed)`` is called after an accepted run-time change (``changed``: name -> new value).
    ``check(values)`` may add node-level rules (raise :class:`ParamError`); it runs at start and
    on every change. ``strict`` makes an override for a name the schema does not know (a typo in
    the YAML or ``-p``) a start-up error (see the module docstring for shared sections);
    ``others`` are names a ``-p`` may mean for another node of the same process (a ``-p``
    reaches every node of it), which are passed over.
    """

    def __init__(self, node, schema: Schema,
                 apply: Callable[[dict, dict], None] | None = None,
                 check: Callable[[dict], None] | None = None, strict: bool = True,
                 others: Sequence[str] = ()):
        self.node = node
        self._others = frozenset(others)   # names another node of this process declares
        self.schema = schema
        self._apply = apply
        self._check = check
        self._pending: dict | None = None
        self.values = self._declare(strict)
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._post_set)

    def __getitem__(self, name: str) -> Any:
        return self.values[name]

    # -- start ------------------------------------------------------------------------------
    def _declare(self, strict: bool) -> dict:
        node = self.node
        overrides = compat.parameter_overrides(node)
        files, given_by_p = ros_arguments(command_line(node))
        given = file_values(files, node.get_fully_qualified_name()) if files else {}
        if strict:
            shared = []
            for name in overrides:
                if name in self.schema or is_ros_own(name) or name in self._others:
                    continue
                if name not in given_by_p and name in given and not given[name][1]:
                    shared.append(name)   # only from a wildcard section: another node's
                    continue
                exc = ParamError(name, _from_ros(overrides[name].value),
                                 "unknown parameter of this node")
                raise StartupError(f"invalid parameter {exc}")
            if shared:
                node.get_logger().warning(
                    "ignoring parameters this node does not have, from params-file sections "
                    "shared with other nodes: " + ", ".join(sorted(shared)))
        self._check_params_files(overrides, given, given_by_p)
        start = {}
        for p in self.schema:
            value = p.default
            if p.name in overrides:
                value = _from_ros(overrides[p.name].value)
                if value is None and p.kind.endswith("[]"):
                    value = ()    # rcl's value of an empty YAML list: it has no type
            try:
                start[p.name] = p.check(value)   # an int for a float is taken as a float here
            except ParamError as exc:
                raise StartupError(f"invalid parameter {exc}") from None
        for name, value in overrides.items():   # per-joint map entries (gains.<joint>.<name>)
            if name not in self.schema.by_name and name in self.schema:
                start[name] = _from_ros(value.value)
        try:
            values = self.schema.validate(start)
            if self._check is not None:
                self._check(values)
        except ParamError as exc:
            raise StartupError(f"invalid parameter {exc}") from None
        except ArithmeticError as exc:   # the core overflowed on values its rules let pass
            raise StartupError(f"invalid parameters: they cannot be evaluated together "
                               f"({type(exc).__name__}: {exc})") from None
        for name, p in self.schema.declared(values):
            try:
                node.declare_parameter(name, _ros_value(p, values[name]), descriptor_for(p),
                                       ignore_override=True)
            except Exception as exc:  # pragma: no cover - rclpy refusing a value we accepted
                raise StartupError(f"invalid parameter {name}={values[name]!r}: "
                                   f"{type(exc).__name__}: {exc}") from None
        return values

    def _check_params_files(self, overrides: Mapping, given: Mapping, given_by_p) -> None:
        """What the params files give must be valid and must be what rcl delivered: rcl merges
        several files by type, not by order, and silently keeps an earlier file's value when a
        later one has another type."""
        for name, (value, _) in given.items():
            if name not in self.schema or name in given_by_p:
                continue   # unknown names are handled above; -p replaces whatever the files say
            p = self.schema.param_of(name)
            value = yaml_number(p.kind, value)
            try:
                want = p.check(value)
            except ParamError as exc:
                raise StartupError(f"invalid parameter {exc}") from None
            if name not in overrides:
                continue
            try:
                got = p.check(_from_ros(overrides[name].value))
            except ParamError:
                continue   # refused below, with the value rcl delivered
            if got != want:
                shown = list(got) if isinstance(got, tuple) else got
                raise StartupError(
                    f"invalid parameter {name}={value!r}: given with another type than in an "
                    f"earlier params file, whose {shown!r} rcl keeps instead; write it as a "
                    f"{p.kind} in every file")

    # -- run time ---------------------------------------------------------------------------
    def _candidate(self, parameters: Sequence[Parameter]) -> dict | None:
        mine = [p for p in parameters if p.name in self.schema]
        if not mine:
            return None
        candidate = dict(self.values)
        for p in mine:
            if p.type_ == Parameter.Type.NOT_SET:
                raise ParamError(p.name, None, "cannot be undeclared")
            candidate[p.name] = _from_ros(p.value)
        try:
            values = self.schema.validate(candidate)
            if self._check is not None:
                self._check(values)
        except ArithmeticError as exc:   # the core overflowed on values its rules let pass
            name, value = ((mine[0].name, _from_ros(mine[0].value)) if len(mine) == 1
                           else ("(parameters)", None))
            raise ParamError(name, value,
                             f"cannot be evaluated: {type(exc).__name__}: {exc}") from None
        return values

    def _on_set(self, parameters: list) -> SetParametersResult:
        try:
            values = self._candidate(parameters)
        except ParamError as exc:
            self.node.get_logger().warning(f"refused: {exc}")
            return SetParametersResult(successful=False, reason=str(exc))
        except Exception as exc:  # a bug in a check must refuse, not crash the node
            return SetParametersResult(successful=False, reason=f"{type(exc).__name__}: {exc}")
        self._pending = values
        return SetParametersResult(successful=True)

    def _post_set(self, parameters: list) -> None:
        values, self._pending = self._pending, None
        if values is None:
            return
        changed = {k: v for k, v in values.items() if v != self.values.get(k)}
        self.values = values
        if changed and self._apply is not None:
            try:
                self._apply(values, changed)
            except Exception as exc:
                self.node.get_logger().error(
                    f"accepted {sorted(changed)} but could not apply it: "
                    f"{type(exc).__name__}: {exc}")


def help_text(program: str, schemas: Sequence[Schema]) -> str:
    """``--help`` of an executable: the ros-args usage and each schema parameter on one line."""
    lines = [f"usage: {program} [--help] [--ros-args [-p NAME:=VALUE] [--params-file FILE] "
             "[-r FROM:=TO] [-r __ns:=/NAMESPACE] [--log-level LEVEL] ...]", ""]
    for schema in schemas:
        if schema.description:
            lines.append(schema.description.strip().splitlines()[0])
        lines.append(f"parameters of {schema.node_name} (see doc/parameters.md):")
        for p in schema:
            d = p.default
            d = list(d) if isinstance(d, tuple) else d
            unit = f" [{p.unit}]" if p.unit else ""
            rule = f"; {p.rule()}" if p.rule() else ""
            ro = "" if not p.read_only else "; read-only"
            lines.append(f"  {p.name} ({p.kind}, default {d!r}{unit}{rule}{ro}): {p.description}")
        for prefix, m in schema.maps.items():
            lines.append(f"  {prefix}.<joint>.<name> (per joint of joints, default: the flat "
                         f"<name>): {m.description}; <name> one of {', '.join(m.names)}")
        lines.append("")
    return "\n".join(lines)
