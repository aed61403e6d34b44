"""Parameter schemas: one per node, the single source of truth for its parameters.

A :class:`Schema` lists a node's :class:`Param` entries (name, default, unit, range,
description, run-time changeable or not) and builds from a full set of values the core object
the node runs; the ROS node declares and validates its parameters from it, the in-process runner
validates what a ROS parameter file gives it (read by ``piezo_control.interfaces.params_files``,
the nodes' matcher), and ``config/paper.yaml`` and ``doc/parameters.md`` are generated from it
(``python -m piezo_sim.config``). :meth:`Param.check` checks what one value can be checked for
alone; :meth:`Schema.validate` then builds the core object, whose constructor enforces the
rules that tie several values together. Every refusal is a ``rules.ParamError`` naming the
parameter. No ROS import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import yaml

from piezo_control.core.rules import ParamError, bounds_text, check_bounds

__all__ = ["JointMap", "Param", "ParamError", "Schema"]


_KINDS = ("bool", "int", "float", "str", "float[]", "str[]")


def _kind_of(default: Any) -> str:
    if isinstance(default, bool):
        return "bool"
    if isinstance(default, int):
        return "int"
    if isinstance(default, float):
        return "float"
    if isinstance(default, str):
        return "str"
    if isinstance(default, (tuple, list)):
        if all(isinstance(v, str) for v in default) and len(default) > 0:
            return "str[]"
        return "float[]"
    raise TypeError(f"unsupported parameter default {default!r}")


@dataclass(frozen=True)
class Param:
    """One parameter: its name, default, unit, description and single-value rules.

    ``low``/``high`` bound numbers (every element of an array); ``low_open``/``high_open`` make a
    bound strict (``> 0`` rather than ``>= 0``). ``read_only`` parameters can only be given at
    start (YAML or ``-p``): changing them while running makes no sense (rates, QoS, joint name).
    """

    name: str
    default: Any
    description: str
    unit: str = ""
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple | None = None
    read_only: bool = False
    length: int | None = None
    min_length: int = 0
    type: str | None = None       # the kind, where the default does not tell (an empty list)

    @property
    def kind(self) -> str:
        """'bool', 'int', 'float', 'str', 'float[]' or 'str[]' (the ROS parameter type)."""
        return self.type or _kind_of(self.default)

    def rule(self) -> str:
        """Human-readable statement of the single-value rules (for errors and the docs)."""
        bound = bounds_text(self.low, self.high, self.low_open, self.high_open)
        parts = [bound] if bound else []
        if self.choices:
            parts.append("one of " + ", ".join(map(str, self.choices)))
        if self.length is not None:
            parts.append(f"{self.length} elements")
        elif self.min_length:
            parts.append(f"at least {self.min_length} elements")
        return "; ".join(parts)

    def _check_number(self, v: Any, where: str) -> Any:
        if not math.isfinite(v):
            raise ParamError(self.name, v, f"{where}must be finite")
        return check_bounds(self.name, v, self.low, self.high, self.low_open, self.high_open,
                            where=where)

    def check(self, value: Any) -> Any:
        """Return ``value`` normalised to this parameter's type, or raise :class:`ParamError`."""
        kind = self.kind
        if kind == "bool":
            if not isinstance(value, bool):
                raise ParamError(self.name, value, "must be a bool")
            return value
        if kind == "str":
            if not isinstance(value, str):
                raise ParamError(self.name, value, "must be a string")
            if self.choices and value not in self.choices:
                raise ParamError(self.name, value, "must be " + self.rule())
            return value
        if kind in ("int", "float"):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ParamError(self.name, value, f"must be a number ({kind})")
            if kind == "int":
                if isinstance(value, float):
                    if not value.is_integer():
                        raise ParamError(self.name, value, "must be an integer")
                    value = int(value)
            else:
                value = float(value)
            return self._check_number(value, "")
        # arrays
        if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
            raise ParamError(self.name, value, "must be a list")
        items = list(value)
        if self.length is not None and len(items) != self.length:
            raise ParamError(self.name, value, f"must have {self.length} elements")
        if len(items) < self.min_length:
            raise ParamError(self.name, value, f"must have at least {self.min_length} elements")
        if kind == "str[]":
            if not all(isinstance(v, str) for v in items):
                raise ParamError(self.name, value, "must be a list of strings")
            return tuple(items)
        out = []
        for i, v in enumerate(items):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ParamError(self.name, value, f"element {i} must be a number")
            out.append(self._check_number(float(v), f"element {i} "))
        return tuple(out)


@dataclass(frozen=True)
class JointMap:
    """Per-joint values of some of a schema's parameters, as generate_parameter_library's
    ``__map_joints`` gives joint_trajectory_controller its ``gains.<joint>.p``: for every joint
    of the schema's ``joints`` parameter, ``<prefix>.<joint>.<name>`` for each of ``names``
    (flat parameters of the schema), with the flat parameter's rules. A joint the map does not
    name takes the flat value (the flat parameters are every joint's defaults)."""

    prefix: str
    names: tuple
    description: str


JOINTS = "joints"              # the parameter that lists the joints of a schema with maps
JOINT_NAME = "joint_name"      # the one joint when ``joints`` is empty


class Schema:
    """The parameters of one node and the builder of the core object they configure.

    ``maps`` (:class:`JointMap`) add per-joint parameters over the joints ``values["joints"]``
    names (empty: the one joint ``joint_name``). With one joint a given ``<prefix>.<joint>.
    <name>`` is folded into the flat parameter and nothing more is declared; with several, the
    full values hold every joint's every map entry (given, else the flat value) and those are
    the parameters a node declares (:meth:`declared`): the flat ones of a map are then only the
    defaults a params file gives, as a joint_trajectory_controller's parameters are per joint.
    """

    def __init__(self, node_name: str, params: Sequence[Param],
                 build: Callable[[Mapping[str, Any]], Any], description: str = "",
                 maps: Sequence[JointMap] = ()):
        self.node_name = node_name
        self.params = tuple(params)
        self.by_name = {p.name: p for p in self.params}
        if len(self.by_name) != len(self.params):
            raise ValueError(f"{node_name}: duplicate parameter names")
        self._build = build
        self.description = description
        self.maps = {m.prefix: m for m in maps}
        for m in maps:
            missing = [n for n in m.names if n not in self.by_name]
            if missing or JOINTS not in self.by_name:
                raise ValueError(f"{node_name}: map {m.prefix!r} needs '{JOINTS}' and its "
                                 f"flat parameters ({missing})")
        self.mapped = frozenset(n for m in maps for n in m.names)

    def __iter__(self):
        return iter(self.params)

    def __contains__(self, name: str) -> bool:
        return name in self.by_name or self._map_entry(name) is not None

    def _map_entry(self, name: str):
        """``(prefix, joint, flat name)`` of a map parameter's name, or None."""
        head, _, rest = name.partition(".")
        joint, _, flat = rest.rpartition(".")
        m = self.maps.get(head)
        if m is None or not joint or flat not in m.names:
            return None
        return head, joint, flat

    def param_of(self, name: str) -> Param:
        """The :class:`Param` whose rules ``name`` follows (a map entry: its flat one)."""
        p = self.by_name.get(name)
        if p is not None:
            return p
        entry = self._map_entry(name)
        if entry is None:
            raise KeyError(name)
        return self.by_name[entry[2]]

    def defaults(self) -> dict:
        """Every parameter's default, as normalised values (tuples for arrays)."""
        return {p.name: p.check(p.default) for p in self.params}

    @staticmethod
    def joints(values: Mapping[str, Any]) -> tuple:
        """The joints ``values`` configure: ``joints``, or ``(joint_name,)`` when it is empty
        (a schema without ``joint_name``, a stage driver's: its one channel, ``("",)``)."""
        return tuple(values.get(JOINTS) or (values.get(JOINT_NAME, ""),))

    def values_for(self, values: Mapping[str, Any], joint: str) -> dict:
        """The flat values of one joint: every map entry of ``joint`` in place of its flat
        parameter (the full values themselves with one joint)."""
        out = dict(values)
        if len(self.joints(values)) > 1:
            for prefix, m in self.maps.items():
                for n in m.names:
                    out[n] = values[f"{prefix}.{joint}.{n}"]
        return out

    def declared(self, values: Mapping[str, Any]) -> list:
        """``(name, Param)`` of every parameter a node declares with these values: the flat
        ones, and with several joints the map entries instead of the flat ones they map."""
        if not self.maps or len(self.joints(values)) == 1:
            return [(p.name, p) for p in self.params]
        joints = self.joints(values)
        out = [(p.name, p) for p in self.params if p.name not in self.mapped]
        for prefix, m in self.maps.items():
            for j in joints:
                out += [(f"{prefix}.{j}.{n}", self.by_name[n]) for n in m.names]
        return out

    def validate(self, values: Mapping[str, Any], *, partial_ok: bool = True) -> dict:
        """Check ``values`` over the defaults; return the full normalised dict.

        Unknown names are an error (a typo in a YAML file must not be silently ignored), and so
        is a map entry of a joint the node does not have. The core object is built once to
        enforce the rules that involve several parameters; its error is re-raised as a
        :class:`ParamError` naming the offending parameter.
        """
        full = self.defaults()
        entries = {}
        for name, value in values.items():
            p = self.by_name.get(name)
            if p is not None:
                full[name] = p.check(value)
            elif self._map_entry(name) is not None:
                entries[name] = value
            else:
                raise ParamError(name, value, f"unknown parameter of node '{self.node_name}'")
        if self.maps:
            self._resolve_maps(full, entries)
        self.build(full)
        return full

    def _resolve_maps(self, full: dict, entries: dict) -> None:
        joints = self.joints(full)
        unnamed = not full.get(JOINTS) and JOINT_NAME not in full     # a driver's one channel
        if not unnamed and (len(set(joints)) != len(joints) or not all(joints)):
            raise ParamError(JOINTS, list(joints), "must be distinct, non-empty names")
        for j in joints:
            if "." in j or "/" in j:
                raise ParamError(JOINTS, list(joints), f"joint {j!r}: no '.' or '/' in a name "
                                 "(it is part of the map parameters' names)")
        for name, value in entries.items():
            prefix, j, n = self._map_entry(name)
            if unnamed or j not in joints:
                raise ParamError(name, value, f"{j!r} is not one of joints "
                                 f"{[] if unnamed else list(joints)}")
            try:
                entries[name] = self.by_name[n].check(value)
            except ParamError as exc:       # named as given: gains.y.k_p, not k_p
                raise ParamError(name, value, exc.rule) from None
        if len(joints) == 1:           # one joint: a given entry is the flat value
            for name, value in entries.items():
                full[self._map_entry(name)[2]] = value
            return
        for prefix, m in self.maps.items():
            for j in joints:
                for n in m.names:
                    key = f"{prefix}.{j}.{n}"
                    full[key] = entries.get(key, full[n])

    def build(self, values: Mapping[str, Any]) -> Any:
        """Build the core object from a full, single-value-checked dict of values."""
        try:
            return self._build(values)
        except ParamError:         # the core's own cross-checks (eq. 20, v_min < v_max, ...)
            raise
        except ValueError as exc:  # any other refusal of the core, named as well as it can be
            name = getattr(exc, "name", None) or "(parameters)"
            value = getattr(exc, "value", values.get(name))
            rule = getattr(exc, "rule", None) or str(exc)
            raise ParamError(name, value, rule) from exc

    # --- YAML in the ROS parameter-file form (read by piezo_control.interfaces.params_files)
    def yaml_text(self, values: Mapping[str, Any] | None = None) -> str:
        """This node's section of a ROS parameter file, one commented line per parameter."""
        values = self.defaults() if values is None else values
        lines = [f"/**/{self.node_name}:", "  ros__parameters:"]
        for p in self.params:
            v = values[p.name]
            v = list(v) if isinstance(v, tuple) else v
            unit = f" [{p.unit}]" if p.unit else ""
            if v == []:      # rcl cannot type an empty list: left out, shown as a comment
                lines.append(f"    # {p.name}: []  # {p.description}{unit}")
                continue
            text = yaml.safe_dump(v, default_flow_style=True, width=1000).strip()
            if text.endswith("\n..."):
                text = text[:-4].strip()
            text = text.removesuffix("...").strip()
            lines.append(f"    {p.name}: {text}  # {p.description}{unit}")
        return "\n".join(lines) + "\n"

    def markdown_table(self) -> str:
        """The Markdown table of this node's parameters (``doc/parameters.md``)."""
        rows = [f"| parameter | default | unit | rule | run-time | description |",
                "|---|---|---|---|---|---|"]
        for p in self.params:
            d = p.default
            if isinstance(d, (tuple, list)):
                d = "[" + ", ".join(f"{x:g}" if isinstance(x, float) else str(x) for x in d) + "]"
            elif isinstance(d, float):
                d = f"{d:g}"
            desc = p.description.replace("|", "\\|")  # a '|' would split the table's cell
            rows.append(f"| `{p.name}` | `{d}` | {p.unit} | {p.rule()} | "
                        f"{'no' if p.read_only else 'yes'} | {desc} |")
        for prefix, m in self.maps.items():
            names = ", ".join(f"`{n}`" for n in m.names)
            rows.append(f"| `{prefix}.<joint>.<name>` | the flat value | | the flat one's | "
                        f"per name | {m.description}; `<name>` one of {names} |")
        return "\n".join(rows) + "\n"
