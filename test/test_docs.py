"""The docs stay true: every name README.md, doc/*.md and BENCHMARKS.md put in backticks (and
every command of their code blocks) resolves against the repository, as test_structure does for
the imports, so that a moved or renamed module, file, function, class, executable, launch
argument, parameter or command-line option fails here, naming the file, the line and the name.
The generated documents are what their generators write today.

What a span is taken for, in order: a command (``python -m MOD ...``, an executable of
``setup.py``, ``ros2 run|launch piezo_control ...``: the module exists, its options parse with
its own argparse parser, ``-p`` names a parameter of that node's schema, ``name:=value`` a launch
argument), an environment variable, a path (exists in the repository, or under an output
folder a command of the same page names), a ROS message type, a ROS name, a dotted Python name
(module, then attributes; ``Class.member``), a plain name (defined or used in the package's
code, a parameter, an executable). Maths, units and prose (non-ASCII, spaces) are not names.
Nothing is run: the modules' ``main`` is called with ``ArgumentParser.parse_args`` stopped right
after the parse. So a command in backticks is written complete, with its required arguments;
what varies is a placeholder (``BAG``, ``N``, ``<name>``, ``law|pid``), given a value of the
option's type. A name of BENCHMARKS.md past section 5 is fixed in ``bench/sections/``. :data:`ALLOWED` lists the few names no rule can resolve, each with its reason.
"""

from __future__ import annotations

import argparse
import ast
import functools
import glob
import importlib
import importlib.util
import os
import re
import shlex
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OWN = ("piezo_control", "piezo_sim", "bench")
CODE = OWN + ("launch", "test")
DOCS = ["README.md", "BENCHMARKS.md"] + sorted(
    os.path.relpath(p, ROOT) for p in glob.glob(os.path.join(ROOT, "doc", "*.md")))

# name -> why no rule resolves it (kept small: each entry is a name the docs need and the code
# cannot hold)
ALLOWED = {
    "lo-hi": "the form of PIEZO_TEST_DOMAINS, not a name",
    "trajectory.cpp": "ros2_controllers' source, cited for the rules the controller follows",
    "joint_trajectory_controller.cpp": "the same",
    "interpolate_between_points": "a function of that source",
    "validate_trajectory_msg": "a function of that source",
    "update_rate": "ros2_control's controller_manager parameter, cited",
    "--durations": "pytest's own option",
    "piezo_control.stage_drivers": "the entry-point group of the stage drivers (setup.py)",
    "--max-cache-size": "ros2 bag record's option, cited (doc/recording.md)",
    "--max-bag-duration": "the same",
    "--compression-mode": "the same",
    "file": "the value of --compression-mode, cited",
    "/rosout": "rclpy's log topic, which every node publishes (doc/security.md)",
    "/parameter_events": "rclpy's parameter-event topic, the same",
}
# ROS's own environment variables (ROS 2 Jazzy), which the package reads through rcl
ROS_ENV = {"ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_STATIC_PEERS",
           "RMW_IMPLEMENTATION", "ROS_LOCALHOST_ONLY", "OPENBLAS_NUM_THREADS", "PYTHONPATH",
           "SUBNET", "LOCALHOST", "OFF", "SYSTEM_DEFAULT",     # (and the values of the range)
           # SROS2's, which rcl reads (doc/security.md)
           "ROS_SECURITY_ENABLE", "ROS_SECURITY_STRATEGY", "ROS_SECURITY_KEYSTORE",
           "ROS_SECURITY_ENCLAVE_OVERRIDE", "Enforce"}
# commands of other tools: only the paths among their arguments are checked
FOREIGN = {"pip", "colcon", "source", "rosdep", "git", "cd", "head", "date", "time", "kill",
           "ps", "cat", "ls", "chrt", "taskset", "rqt", "echo", "sudo", "nice", "export"}
# the node modules and the schemas of their parameters (piezo_loop: the three loop nodes)
NODE_SCHEMAS = {
    "piezo_sim.nodes.plant": ("piezo_sim.core.schema", ["PLANT"]),
    "piezo_control.nodes.trajectory": ("piezo_control.core.schemas", ["TRAJECTORY"]),
    "piezo_control.nodes.controller": ("piezo_control.core.schemas", ["CONTROLLER"]),
    "piezo_control.nodes.recorder": ("piezo_control.recording.schema", ["RECORDER"]),
    "piezo_control.nodes.identify": ("piezo_control.identification.schema", ["IDENTIFY"]),
    "piezo_control.examples.planner": ("piezo_control.examples.path", ["PLANNER"]),
}
LOOP = ["piezo_sim.nodes.plant", "piezo_control.nodes.trajectory",
        "piezo_control.nodes.controller"]
# ``identify --bag`` is the offline identification, whose options are its pipeline's
OFFLINE = {"piezo_control.nodes.identify": "piezo_control.identification.pipeline:cli"}
ROS_BUILTIN_PARAMS = {"use_sim_time"}
FILE_EXT = (".py", ".md", ".yaml", ".yml", ".json", ".png", ".toml", ".xml", ".cfg", ".txt",
            ".mcap")
PLACEHOLDER = re.compile(r"^(?:[A-Z][A-Z0-9_]*|<[^>]+>|\.\.\.|…|\[.*\])$")


# ------------------------------------------------------------------------------------------
# What the repository defines
# ------------------------------------------------------------------------------------------

def _py_files():
    out = [os.path.join(ROOT, "setup.py")]
    for top in CODE:
        for dirpath, _, names in os.walk(os.path.join(ROOT, top)):
            out += [os.path.join(dirpath, n) for n in names if n.endswith(".py")]
    # not this file: the names of its own examples must not resolve through it
    return sorted(p for p in out if os.path.abspath(p) != os.path.abspath(__file__))


def _dotted(path):
    rel = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
    return rel[: -len(".__init__")] if rel.endswith(".__init__") else rel


class Universe:
    """Every module, top-level name, class member, identifier, attribute and string constant
    of the code; the executables, launch arguments and command-line options."""

    def __init__(self):
        self.modules = {}          # dotted -> file
        self.top = {}              # dotted module -> top-level names
        self.classes = {}          # class name -> member names (every class of that name)
        self.names = set()         # identifiers, attributes, keywords, string constants
        self.options = set()       # every "--option" string of the code
        self.bases = {}            # class name -> the names of its bases
        for path in _py_files():
            with open(path, encoding="utf-8") as fh:
                tree = ast.parse(fh.read())
            dotted = _dotted(path)
            self.modules[dotted] = path
            self.top[dotted] = _top_names(tree)
            for node in ast.walk(tree):
                self._take(node)
        for path in glob.glob(os.path.join(ROOT, "*.*")) + glob.glob(
                os.path.join(ROOT, "config", "*.yaml")):
            if path.endswith((".xml", ".cfg", ".toml", ".yaml")):
                with open(path, encoding="utf-8") as fh:
                    self.names |= set(re.findall(r"[A-Za-z_][\w-]*", fh.read()))
        for path in glob.glob(os.path.join(ROOT, "bench", "results", "*.json")):
            with open(path, encoding="utf-8") as fh:     # the stored results' keys
                self.names |= set(re.findall(r'"(\w+)":', fh.read()))
        for cls in list(self.classes):
            self.classes[cls] = self.members(cls)
        for path in ("pyproject.toml", "setup.cfg", os.path.join(".ci", "run")):
            with open(os.path.join(ROOT, path), encoding="utf-8") as fh:   # pytest's addopts
                self.options |= set(re.findall(r"(?<![\w-])--[a-z][\w-]*", fh.read()))
        with open(os.path.join(ROOT, "setup.py"), encoding="utf-8") as fh:
            self.executables = dict(re.findall(r'"(\w+) = ([\w.]+:\w+)"', fh.read()))
        self.launch_args = set()
        for path in glob.glob(os.path.join(ROOT, "launch", "*.py")):
            with open(path, encoding="utf-8") as fh:
                self.launch_args |= set(re.findall(r'DeclareLaunchArgument\(\s*"(\w+)"',
                                                   fh.read()))

    def _take(self, node):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            self.names.add(node.name)
            if isinstance(node, ast.ClassDef):
                self.classes.setdefault(node.name, set()).update(_top_names(node))
                self.bases.setdefault(node.name, set()).update(
                    b.id if isinstance(b, ast.Name) else getattr(b, "attr", "")
                    for b in node.bases)
        elif isinstance(node, ast.Name):
            self.names.add(node.id)
        elif isinstance(node, ast.Attribute):
            self.names.add(node.attr)
        elif isinstance(node, ast.arg):
            self.names.add(node.arg)
        elif isinstance(node, ast.keyword) and node.arg:
            self.names.add(node.arg)
        elif isinstance(node, ast.alias):
            self.names |= set((node.asname or node.name).split("."))
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            value = node.value
            self.names.add(value)
            self.names |= set(re.findall(r"[\w~/.*-]+", value))
            if value.startswith("--"):
                self.options.add(value)

    def members(self, cls, seen=()):
        """A class's members with those of its bases (every class of each name)."""
        out = set(self.classes.get(cls, ()))
        for base in self.bases.get(cls, ()):
            if base not in seen and base != cls:
                out |= self.members(base, seen + (cls,))
        return out

    @functools.cached_property
    def params(self):
        """Node module -> the parameter names of its schemas (and rcl's own)."""
        out = {}
        for module, (schema_module, attrs) in NODE_SCHEMAS.items():
            mod = importlib.import_module(schema_module)
            out[module] = {p.name for a in attrs for p in getattr(mod, a)} | ROS_BUILTIN_PARAMS
        out["piezo_sim.nodes.composed"] = set().union(*(out[m] for m in LOOP))
        return out


def _top_names(tree):
    """The names a module or class body defines (functions, classes, assignments, imports)."""
    names = set()
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            for t in (node.targets if isinstance(node, ast.Assign) else [node.target]):
                names |= {n.id for n in ast.walk(t) if isinstance(n, ast.Name)}
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names}
    return names


@functools.lru_cache(maxsize=None)
def universe():
    return Universe()


# ------------------------------------------------------------------------------------------
# The spans of a page
# ------------------------------------------------------------------------------------------

FENCE = re.compile(r"^```([^\n]*)\n(.*?)^```", re.S | re.M)
SPAN = re.compile(r"`([^`\n]+(?:\n[^`\n]+)?)`")
LINK = re.compile(r"\]\(([^)\s#]+)(?:#[^)]*)?\)")


def spans(text):
    """``(line, kind, text)`` of a page: ``command`` for each command line of a code block
    (continuations joined, comments dropped), ``span`` for each inline code span, ``link``
    for each relative Markdown link."""
    out = []
    blanked = text
    for m in FENCE.finditer(text):
        if m.group(1).strip() in ("python", "text"):   # source (a test runs it), or output
            blanked = blanked.replace(m.group(0), "\n" * m.group(0).count("\n"), 1)
            continue
        first = text.count("\n", 0, m.start(2)) + 1
        lines = m.group(2).split("\n")
        i = 0
        while i < len(lines):
            start, line = i, lines[i]
            while line.endswith("\\") and i + 1 < len(lines):
                i += 1
                line = line[:-1] + " " + lines[i].strip()
            line = re.sub(r"(^|\s)#.*$", "", line).strip()
            if line:
                out.append((first + start, "command", line))
            i += 1
        blanked = blanked.replace(m.group(0), "\n" * m.group(0).count("\n"), 1)
    for m in SPAN.finditer(blanked):
        out.append((blanked.count("\n", 0, m.start()) + 1, "span", m.group(1).replace("\n", " ")))
    for m in LINK.finditer(blanked):
        if "://" not in m.group(1):
            out.append((blanked.count("\n", 0, m.start()) + 1, "link", m.group(1)))
    return sorted(out)


# ------------------------------------------------------------------------------------------
# Resolving one name
# ------------------------------------------------------------------------------------------

class Page:
    """The checks of one page; ``problems`` collects ``"file:line: `name`: why"``."""

    def __init__(self, path, text):
        self.path, self.text = path, text
        self.u = universe()
        self.problems = []
        # what the page's own commands create or name (outputs, files written by them)
        self.outputs = set()
        for _, kind, line in spans(text):
            if kind == "command" or (kind == "span" and " " in line):
                self.outputs |= {t.rstrip("/") for t in _split(line) if "/" in t or "." in t}

    def check(self):
        for line, kind, text in spans(self.text):
            why = (self.link(text) if kind == "link" else self.command(text)
                   if kind == "command" else self.span(text))
            if why:
                self.problems.append(f"{self.path}:{line}: `{text}`: {why}")
        return self.problems

    # -- kinds ------------------------------------------------------------------------------
    def link(self, target):
        path = os.path.normpath(os.path.join(os.path.dirname(self.path), target))
        return None if os.path.exists(os.path.join(ROOT, path)) else f"no file {path}"

    def span(self, text):
        text = text.strip()
        if text in ALLOWED:
            return None
        tokens = _split(text)
        if not tokens:
            return None
        first = tokens[0]
        if (first in ("python", "python3", ".venv/bin/python", "ros2", *self.u.executables)
                or first in FOREIGN) and len(tokens) > 1:
            return self.command(text)
        if re.fullmatch(r"[A-Z][A-Z0-9_]+=\S*", text):
            return self.env(text.split("=")[0])
        if first in ("-p", "--ros-args", "--params-file") and len(tokens) > 1:
            return self.ros_args(tokens, None)
        if all(":=" in t for t in tokens):
            return self.first([self.launch_arg(t) for t in tokens])
        if first.startswith("--") and not re.search(r"[^\x00-\x7f]", text):
            return self.first([self.option(t) for t in tokens if t.startswith("--")])
        if " " in text or re.search(r"[^\x00-\x7f]", text):
            return None                                  # maths, units, prose, a message
        return self.name(text)

    def name(self, text):
        text = re.sub(r"\(.*\)$|\[\w*\]$", "", text.strip("'\""))   # f(x), a[i] -> f, a
        if re.fullmatch(r"\w+\.\w+=\S+", text):          # section.parameter=value (--set)
            name = text.split("=")[0].split(".")[1]
            return None if any(name in v for v in self.u.params.values()) else \
                f"no parameter {name} in any schema"
        if re.fullmatch(r"\w+=\S+", text):               # name=value: the name
            text = text.split("=")[0]
        if not re.search(r"[A-Za-z]", text) or re.search(r"[+=<>]", text) and "/" not in text:
            return None                                  # a symbol, arithmetic
        if re.fullmatch(r"[0-9a-f]{7,40}", text):
            return None                                  # a commit of the history
        if re.fullmatch(r"[-+]?[\d.eE+-]+%?|[\d.]+[a-zA-Z/%]*", text) or not text:
            return None                                  # a number, a value with its unit
        if text.startswith(("~/", "/")) or ("/" in text and not self.is_path(text)):
            return self.ros_name(text)
        if self.is_path(text):
            return self.file(text)
        if re.fullmatch(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)+", text):
            return self.dotted(text)
        if re.fullmatch(r"[A-Z][A-Z0-9_]+", text) and text.startswith("PIEZO_"):
            return self.env(text)
        if "*" in text:
            pattern = re.compile(re.escape(text).replace(r"\*", r"\w*") + "$")
            return None if any(pattern.match(n) for n in self.u.names) else "matches no name"
        return None if self.known(text) else "not defined or used anywhere in the code"

    def known(self, word):
        u = self.u
        return (word in u.names or word in u.executables or word in u.launch_args
                or word in ROS_ENV or word in u.modules
                or (bool(word.split(".")[0])
                    and importlib.util.find_spec(word.split(".")[0]) is not None)
                if re.fullmatch(r"[\w.]+", word) else word in u.names)

    def is_path(self, text):
        head = text.split("/")[0]
        return (text.endswith(FILE_EXT) or text.endswith("/") or text.startswith("runs/")
                or (head and "/" in text and os.path.exists(os.path.join(ROOT, head))
                    and not head.endswith("_msgs")))

    def file(self, text):
        path = re.sub(r"::\w+$", "", text).rstrip("/")
        pattern = re.sub(r"<[^>]+>", "*", path)
        if path.startswith("../"):
            return None                    # outside the repository: the workplace's, not ours
        if glob.glob(os.path.join(ROOT, pattern)):
            return self.test_id(text) if "::" in text else None
        if "/" not in path and (glob.glob(os.path.join(ROOT, "**", pattern), recursive=True)
                                or path in self.u.names):
            return None                                  # a file named by its name alone
        if any(path == o or path.startswith(o + "/") or pattern == o for o in self.outputs):
            return None                                  # made by a command of this page
        chunks = [c for c in pattern.split("*") if c]
        if "*" in pattern and chunks and all(any(c in n for n in self.u.names) for c in chunks):
            return None                                  # a name the code makes (prefix_x.png)
        return "no such file in the repository (nor made by a command of this page)"

    def test_id(self, text):
        path, _, func = text.partition("::")
        return None if func in _top_names(ast.parse(open(os.path.join(ROOT, path)).read())) \
            else f"no test {func} in {path}"

    def ros_name(self, text):
        if re.fullmatch(r"\w+_(msgs|srvs|interfaces)/(msg/|srv/)?\w+", text):
            return self.message(text)
        if "<" in text or "**" in text:
            return None                                  # a pattern (/**/<node>, /NS/clock)
        parts = [p for p in text.replace("~", "").split("/") if p]
        if not parts or text.lstrip("~/") in self.u.names or text in self.u.names:
            return None
        if all(p in self.u.names or p.isupper() for p in parts):
            return None
        return "no topic, service or name of the code"

    def message(self, text):
        pkg, *rest = text.split("/")
        kind = "srv" if pkg.endswith("srvs") or "srv" in rest else "msg"
        try:
            mod = importlib.import_module(f"{pkg}.{kind}")
        except ImportError:
            return None if importlib.util.find_spec("rclpy") is None else f"no package {pkg}"
        return None if hasattr(mod, rest[-1]) else f"{pkg} has no {kind} {rest[-1]}"

    def dotted(self, text):
        u = self.u
        parts = text.split(".")
        for k in range(len(parts), 0, -1):
            head = ".".join(parts[:k])
            found = [m for m in u.modules if m == head or m.endswith("." + head)]
            if found:
                rest = parts[k:]
                if not rest:
                    return None
                if any(self.attrs(m, rest) for m in found):
                    return None
                return f"{head} has no {rest[0]}"
        if parts[0] in u.classes:
            return None if parts[1] in u.classes[parts[0]] or len(parts) > 2 and all(
                p in u.names for p in parts[1:]) else f"class {parts[0]} has no {parts[1]}"
        if importlib.util.find_spec(parts[0]) is not None and parts[0] not in OWN:
            return self.external(parts)
        if parts[0] in OWN:
            return f"no module {text}"
        return None if all(p in u.names for p in parts) else "not a module, class or field"

    def attrs(self, module, rest):
        u = self.u
        if rest[0] not in u.top[module] and f"{module}.{rest[0]}" not in u.modules:
            return False
        if f"{module}.{rest[0]}" in u.modules:
            return len(rest) == 1 or self.attrs(f"{module}.{rest[0]}", rest[1:])
        return len(rest) == 1 or rest[1] in u.classes.get(rest[0], u.names)

    def external(self, parts):
        for k in range(len(parts), 0, -1):
            try:
                obj = importlib.import_module(".".join(parts[:k]))
            except ImportError:
                continue
            for p in parts[k:]:
                if not hasattr(obj, p):
                    return f"{'.'.join(parts[:k])} has no {p}"
                obj = getattr(obj, p)
            return None
        return "cannot be imported"

    def env(self, name):
        if name in ROS_ENV or name in self.u.names:
            return None
        return "no such environment variable in the code"

    def launch_arg(self, token):
        name = token.split(":=")[0]
        return None if name in self.u.launch_args else "no such launch argument"

    def option(self, token):
        option = token.split("=")[0]
        return None if option in self.u.options else "no such command-line option in the code"

    @staticmethod
    def first(results):
        return next((r for r in results if r), None)

    # -- commands ---------------------------------------------------------------------------
    def command(self, line):
        line = line.replace("$(date +%Y%m%d-%H%M%S)", "DATE")
        for part in re.split(r"\s*(?:&&|;|\|\||\|(?!\w))\s*", line):
            tokens = _split(part)
            while tokens and re.fullmatch(r"[A-Z][A-Z0-9_]*=\S*", tokens[0]):
                why = self.env(tokens.pop(0).split("=")[0])
                if why:
                    return why
            if tokens and tokens[0] == "&":
                tokens = tokens[1:]
            tokens = [t for t in tokens if t != "&"]
            why = tokens and self.one_command(tokens)
            if why:
                return why
        return None

    def one_command(self, tokens):
        u = self.u
        exe = tokens[0]
        if exe in ("python", "python3", ".venv/bin/python") or exe.endswith("/python"):
            if tokens[1:2] != ["-m"]:
                return None
            module, args = tokens[2], tokens[3:]
            if module.split(".")[0] not in OWN:
                return self.first([self.file(a) for a in args if self.is_path(a)
                                   and not a.startswith("runs/")])
            return self.module_command(module, args)
        if exe == "ros2":
            if tokens[1:3] == ["run", "piezo_control"] and len(tokens) > 3:
                return self.one_command(tokens[3:])
            if tokens[1:3] == ["launch", "piezo_control"] and len(tokens) > 3:
                if not os.path.exists(os.path.join(ROOT, "launch", tokens[3])):
                    return f"no launch file {tokens[3]}"
                return self.first([self.launch_arg(t) for t in tokens[4:] if ":=" in t])
            return None                                  # ros2cli's own verbs
        if exe in u.executables:
            module, func = u.executables[exe].split(":")
            return self.module_command(module, tokens[1:], func)
        if os.path.basename(exe) in FOREIGN or PLACEHOLDER.match(exe):
            return None
        return f"{exe}: not a command of the package"

    def module_command(self, module, args, func="main"):
        u = self.u
        if module not in u.modules:
            return f"no module {module}"
        if "--bag" in args and module in OFFLINE:
            module, func = OFFLINE[module].split(":")
        elif module in u.params:
            return self.ros_args(args, module)
        path = u.modules[module]
        if path.endswith("__init__.py"):               # a package: what its __main__ calls
            main = u.modules.get(module + ".__main__")
            if main is None:
                return f"{module} is a package without __main__"
            module, func = _called_main(main)
        if "ArgumentParser" not in open(u.modules[module], encoding="utf-8").read():
            return None                                  # passes its arguments on (bench.suite)
        return parse_with(module, func, args)

    def ros_args(self, args, module):
        if "--ros-args" in args:
            args = args[args.index("--ros-args") + 1:]
        names = self.u.params.get(module) if module else set().union(*self.u.params.values())
        it = iter(args)
        for a in it:
            if a == "-p":
                name = next(it, "").split(":=")[0].split(":")[-1]
                if name not in names and not PLACEHOLDER.match(name):
                    return f"-p {name}: no such parameter of {module or 'any node'}"
            elif a == "--params-file":
                f = next(it, "")
                if self.file(f) and f.startswith("config/"):
                    return f"--params-file {f}: no such file"
        return None


def _split(text):
    try:
        return shlex.split(text, comments=False)
    except ValueError:
        return text.split()


def _called_main(path):
    """``(module, function)`` that a ``__main__.py`` imports and calls."""
    tree = ast.parse(open(path, encoding="utf-8").read())
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.module:
            for a in node.names:
                if a.name in ("main", "cli"):
                    return node.module, a.name
    return _dotted(path), "main"


class _Parsed(Exception):
    pass


class _Refused(Exception):
    pass


def parse_with(module, func, args):
    """Call ``module.func(args)`` with argparse stopped after parsing; why it refused, or None.
    Placeholders (``N``, ``BAG``, ``<x>``, ``a|b``) get a value of the option's own type."""
    original_parse, original_error = argparse.ArgumentParser.parse_args, \
        argparse.ArgumentParser.error

    def parse(self, a=None, namespace=None):
        a = _substituted(self, list(sys.argv[1:] if a is None else a))
        original_parse(self, a, namespace)
        raise _Parsed

    def error(self, message):
        raise _Refused(message)

    argparse.ArgumentParser.parse_args = parse
    argparse.ArgumentParser.error = error
    try:
        getattr(importlib.import_module(module), func)(list(args))
    except _Parsed:
        return None
    except _Refused as exc:
        return f"{module}: {exc}"
    finally:
        argparse.ArgumentParser.parse_args = original_parse
        argparse.ArgumentParser.error = original_error
    return f"{module}.{func} returned without parsing its arguments"


def _actions(parser):
    out = {}
    for action in parser._actions:
        for s in action.option_strings:
            out[s] = action
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out.update(_actions(sub))
    return out


def _substituted(parser, args):
    actions = _actions(parser)
    out = []
    for i, a in enumerate(args):
        action = actions.get(args[i - 1].split("=")[0]) if i else None
        if action is not None and ("|" in a or PLACEHOLDER.match(a)):
            choices = list(action.choices or [])
            alternatives = a.split("|") if "|" in a else []
            if choices:
                bad = [x for x in alternatives if x not in choices]
                a = bad[0] if bad else choices[0]        # a wrong alternative is refused
            elif action.type in (int, float):
                a = "1"
        out.append(a)
    return out


# ------------------------------------------------------------------------------------------
# The tests
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("doc", DOCS)
def test_every_name_in_the_docs_resolves(doc):
    with open(os.path.join(ROOT, doc), encoding="utf-8") as fh:
        problems = Page(doc, fh.read()).check()
    assert problems == [], "names that do not resolve:\n" + "\n".join(problems)


def test_the_checker_catches_stale_names():
    # the stale names of before, and one of each kind
    text = "\n".join([
        "`law.check_stability` and `ros.support.make_executor`",
        "`ros_support.SimClockFeed`, `piezo_control.ros.clock.SimClockFeed`",
        "`python -m bench.ros_loop pingpong-inprocess`",
        "`python -m bench.ros_loop null-subscribers --topics /position`",
        "`python -m bench.tune --which law|nope`",
        "`piezo_sim/core/gone.py`, [a link](doc/gone.md)",
        "`ros2 launch piezo_control closed_loop.launch.py lockstep:=true speed:=2`",
        "`robust_adaptive_controller --ros-args -p k_p:=1.0 -p k_q:=1.0`",
        "`python -m piezo_sim.graph --no-such-option`",
        "`PIEZO_NO_SUCH_VARIABLE=1`, `no_such_parameter_anywhere`",
        "```", "piezo_xyz --config config/paper.yaml --out runs/xyz --fast", "```",
    ])
    problems = Page("README.md", text).check()
    expected = [
        ("README.md:1:", "law.check_stability"), ("README.md:1:", "ros.support.make_executor"),
        ("README.md:2:", "ros_support.SimClockFeed"),
        ("README.md:3:", "the following arguments are required: --out"),
        ("README.md:5:", "invalid choice: 'nope'"),
        ("README.md:6:", "piezo_sim/core/gone.py"), ("README.md:6:", "doc/gone.md"),
        ("README.md:7:", "speed:=2"), ("README.md:8:", "-p k_q"),
        ("README.md:9:", "unrecognized arguments: --no-such-option"),
        ("README.md:10:", "PIEZO_NO_SUCH_VARIABLE"), ("README.md:10:", "no_such_parameter"),
        ("README.md:12:", "unrecognized arguments: --fast"),
    ]
    for where, what in expected:
        assert any(p.startswith(where) and what in p for p in problems), (where, what, problems)
    assert len(problems) == len(expected), problems     # the good names of lines 2, 4 pass


def test_the_map_lists_every_page():
    with open(os.path.join(ROOT, "README.md"), encoding="utf-8") as fh:
        readme = fh.read()
    missing = [d for d in DOCS if d.startswith("doc/") and f"]({d})" not in readme]
    assert missing == [], f"pages missing from the README's map of the docs: {missing}"


def test_benchmarks_md_is_what_its_generator_writes():
    from bench import report
    with open(report.MD, encoding="utf-8") as fh:
        committed = fh.read()
    wanted = report.from_stored(os.path.join(report.RESULTS, "benchmarks.json"), report.MD)
    assert committed == wanted, "BENCHMARKS.md is out of date: run python -m bench.report"


def test_a_kept_section_is_rendered_in_name_order(tmp_path):
    from bench import report
    (tmp_path / "10-b.md").write_text("## 10. B\n\ntext of b\n")
    (tmp_path / "09-a.md").write_text(
        "## 9. A\n\n<!-- generated: identify bench/results/identify.json -->\n\nafter\n")
    text = report.kept_sections(str(tmp_path))
    assert text.index("## 9. A") < text.index("## 10. B")
    assert "random stages of the robustness sweep" in text and "<!-- generated" not in text
    (tmp_path / "11-c.md").write_text("<!-- generated: nothing bench/results/identify.json -->\n")
    with pytest.raises(ValueError, match="unknown generated kind 'nothing'"):
        report.kept_sections(str(tmp_path))


def test_the_parameter_page_is_generated_and_checked(tmp_path, monkeypatch):
    from piezo_sim import config
    assert config.main(["--check"]) == 0
    stale = tmp_path / "doc" / "parameters.md"
    stale.parent.mkdir()
    stale.write_text("# Parameters\n")
    (tmp_path / "config").mkdir()
    monkeypatch.setattr(config, "ROOT", str(tmp_path))
    assert config.main(["--check"]) == 1               # stale (and paper.yaml missing)
    assert config.main(["--write"]) == 0 and config.main(["--check"]) == 0
    assert "| `k_p` | `5000` | V/m |" in stale.read_text()


@pytest.mark.parametrize("kind", ["identify", "realtime", "starvation", "identify_realtime"])
def test_a_generated_line_renders_the_result_as_its_bench_does(kind):
    # the section's table is the one `python -m bench.<kind>` wrote beside its JSON
    import json
    from bench import report
    with open(os.path.join(report.RESULTS, f"{kind}.json"), encoding="utf-8") as fh:
        rendered = report.RENDERERS[kind](json.load(fh))
    with open(os.path.join(report.RESULTS, f"{kind}.md"), encoding="utf-8") as fh:
        assert rendered == fh.read().split("\n", 2)[2]
