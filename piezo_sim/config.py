"""Generate ``config/paper.yaml``, ``doc/parameters.md`` and the named-vector tables of the docs.

    python -m piezo_sim.config --write     # rewrite them
    python -m piezo_sim.config --check     # exit 1 if one is out of date (the test suite runs this)

The schemas are the single source of truth; these files are derived, never edited by hand:
``config/paper.yaml`` and ``doc/parameters.md`` are written whole, and in ``README.md`` and
``doc/*.md`` every ``<!-- params:NODE -->`` / ``<!-- names:VECTOR -->`` block is regenerated.
(It lives in ``piezo_sim`` because only ``piezo_sim`` may see all the schemas.)
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import sys

from piezo_control.core import law, pid
from piezo_control.recording.schema import RECORDER
from piezo_control.core.schemas import CONTROLLER, STATE_EXTRA_DOCS, TRAJECTORY
from piezo_control.drivers.daqmx import DAQMX
from piezo_control.examples.path import PLANNER
from piezo_control.identification.schema import IDENTIFY
from piezo_sim.core.schema import GROUND_TRUTH_DOCS, PLANT

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCHEMAS = (PLANT, TRAJECTORY, CONTROLLER, RECORDER)
# nodes outside the closed loop: a table in doc/parameters.md, no section in the loop's paper.yaml
OTHER_SCHEMAS = (IDENTIFY, PLANNER, DAQMX)
# what a node's table needs said beside it
NOTES = {
    "piezo_plant": "The simulated stage (`piezo_sim/core/schema.py`). Stage parameters "
                   "changed at run time take effect at the next `~/reset`.",
    "trajectory_publisher": "The quintic setpoints (`piezo_control/core/schemas.py`); a "
                            "trajectory set at run time takes effect at `~/restart`.",
    "robust_adaptive_controller": "The paper's law and the PID baseline "
                                  "(`piezo_control/core/schemas.py`); accepted gain changes "
                                  "are bumpless and re-run the (32)/(34) check.",
    "recorder": "The rosbag2 (MCAP) recorder (`piezo_control/recording/schema.py`).",
    "identify": "Identification of a stage (`piezo_control/identification/schema.py`). "
                "Run-time: none (one run per process). The excitation parameters are checked "
                "against the stage's safe range before anything is sent.",
    "xyz_planner": "The XYZ example's planner (`piezo_control/examples/path.py`).",
    "nidaqmx": "The `nidaqmx` stage driver (`piezo_control/drivers/daqmx.py`, doc/daq.md): "
               "with `stage_driver:=nidaqmx` the controller and `identify` hold these on a "
               "parameter node `nidaqmx` beside them (a params file's `/**/nidaqmx` section). "
               "Run-time: none (taken at start).",
}
PARAMETERS_MD = os.path.join("doc", "parameters.md")
PARAMETERS_HEADER = """\
# Parameters

<!-- GENERATED from the node schemas by `python -m piezo_sim.config --write`; do not edit by hand -->

Every node has one schema (`piezo_control/core/schemas.py`, `piezo_sim/core/schema.py`,
`piezo_control/recording/schema.py`, `piezo_control/identification/schema.py`,
`piezo_control/examples/path.py`; a stage driver's: `piezo_control/drivers/daqmx.py`) from
which its ROS parameters (each declared with a
`ParameterDescriptor`: description, unit, range, read-only), their validation,
`config/paper.yaml` and this page are made. *rule*: what a value must satisfy (checked at start,
where an invalid value ends the node with exit code 2 and one line, and on `ros2 param set`,
which refuses it with the reason and keeps the old value); *run-time*: whether `ros2 param set`
may change it. Rules between parameters (eq. 20's `d >= delta_v_hd + epsilon_robust`,
`safe_voltage` within `[v_min, v_max]`, one fewer `move_durations` than `waypoints`) are checked
too. Give them with `--ros-args -p <name>:=<value>` or `--params-file config/paper.yaml`, whose
sections are `/**/<node>` so that they match in any namespace; `<executable> --help` prints the
same list.
"""

HEADER = """\
# The paper's experiment (Section VI gains, Fig. 3 trajectory) on the default simulated stage.
# GENERATED from the node schemas by `python -m piezo_sim.config --write`; do not edit by hand:
# copy it and pass your copy with --params-file (or to piezo_sim.simulate --config).
# `/**/name` matches the node in any namespace (several axes, remapping).
"""


def paper_yaml() -> str:
    return HEADER + "\n".join(s.yaml_text() for s in SCHEMAS)


# the named vectors the nodes publish: README block -> (name, meaning, unit) rows
NAMED_VECTORS = {
    "state_law": law.TERM_DOCS + STATE_EXTRA_DOCS,
    "state_pid": pid.TERM_DOCS + STATE_EXTRA_DOCS,
    "ground_truth": GROUND_TRUTH_DOCS,
}


def names_table(rows) -> str:
    return "".join(["| name | meaning | unit |\n", "|---|---|---|\n"]
                   + [f"| `{n}` | {meaning} | {unit} |\n" for n, meaning, unit in rows])


def readme_tables(text: str) -> str:
    """Markdown with every ``<!-- params:NODE -->...<!-- /params -->`` and
    ``<!-- names:VECTOR -->...<!-- /names -->`` block regenerated."""
    for s in SCHEMAS + OTHER_SCHEMAS:
        pattern = re.compile(rf"(<!-- params:{s.node_name} -->\n).*?(<!-- /params -->)", re.S)
        text = pattern.sub(lambda m: m.group(1) + s.markdown_table() + m.group(2), text)
    for key, rows in NAMED_VECTORS.items():
        pattern = re.compile(rf"(<!-- names:{key} -->\n).*?(<!-- /names -->)", re.S)
        text = pattern.sub(lambda m: m.group(1) + names_table(rows) + m.group(2), text)
    return text


def parameters_md() -> str:
    """``doc/parameters.md``: one section per node, its note and its table."""
    parts = [PARAMETERS_HEADER]
    for s in SCHEMAS + OTHER_SCHEMAS:
        parts.append(f"\n## `{s.node_name}`\n\n{NOTES[s.node_name]}\n\n{s.markdown_table()}")
    return "".join(parts)


def targets() -> dict:
    """Path -> the text it must have (the docs' blocks only where the file exists)."""
    out = {os.path.join(ROOT, "config", "paper.yaml"): paper_yaml(),
           os.path.join(ROOT, PARAMETERS_MD): parameters_md()}
    docs = [os.path.join(ROOT, "README.md")] + sorted(
        glob.glob(os.path.join(ROOT, "doc", "*.md")))
    for path in docs:
        if path not in out and os.path.exists(path):
            with open(path, encoding="utf-8") as fh:
                out[path] = readme_tables(fh.read())
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--write", action="store_true")
    group.add_argument("--check", action="store_true")
    args = parser.parse_args(argv)
    stale = []
    for path, wanted in targets().items():
        current = open(path, encoding="utf-8").read() if os.path.exists(path) else None
        if current != wanted:
            stale.append(path)
            if args.write:
                os.makedirs(os.path.dirname(path), exist_ok=True)
                with open(path, "w", encoding="utf-8") as fh:
                    fh.write(wanted)
    if args.check and stale:
        print("out of date (run python -m piezo_sim.config --write): " + ", ".join(stale))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
