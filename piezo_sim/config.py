"""Generate ``config/paper.yaml`` and the README's parameter (and named-vector) tables.

    python -m piezo_sim.config --write     # rewrite both
    python -m piezo_sim.config --check     # exit 1 if either is out of date (the test suite runs this)

The schemas are the single source of truth; these files are derived, never edited by hand.
(It lives in ``piezo_sim`` because only ``piezo_sim`` may see all three schemas.)
"""

from __future__ import annotations

import argparse
import os
import re
import sys

from piezo_control.core import law, pid
from piezo_control.recording.schema import RECORDER
from piezo_control.core.schemas import CONTROLLER, STATE_EXTRA_DOCS, TRAJECTORY
from piezo_control.examples.path import PLANNER
from piezo_control.identification.schema import IDENTIFY
from piezo_sim.core.schema import GROUND_TRUTH_DOCS, PLANT

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCHEMAS = (PLANT, TRAJECTORY, CONTROLLER, RECORDER)
# nodes outside the closed loop: a README table, no section in the loop's paper.yaml
OTHER_SCHEMAS = (IDENTIFY, PLANNER)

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
    """README text with every ``<!-- params:NODE -->...<!-- /params -->`` and
    ``<!-- names:VECTOR -->...<!-- /names -->`` block regenerated."""
    for s in SCHEMAS + OTHER_SCHEMAS:
        pattern = re.compile(rf"(<!-- params:{s.node_name} -->\n).*?(<!-- /params -->)", re.S)
        text = pattern.sub(lambda m: m.group(1) + s.markdown_table() + m.group(2), text)
    for key, rows in NAMED_VECTORS.items():
        pattern = re.compile(rf"(<!-- names:{key} -->\n).*?(<!-- /names -->)", re.S)
        text = pattern.sub(lambda m: m.group(1) + names_table(rows) + m.group(2), text)
    return text


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--write", action="store_true")
    group.add_argument("--check", action="store_true")
    args = parser.parse_args(argv)
    targets = {os.path.join(ROOT, "config", "paper.yaml"): paper_yaml()}
    readme = os.path.join(ROOT, "README.md")
    if os.path.exists(readme):
        with open(readme, encoding="utf-8") as fh:
            targets[readme] = readme_tables(fh.read())
    stale = []
    for path, wanted in targets.items():
        current = open(path, encoding="utf-8").read() if os.path.exists(path) else None
        if current != wanted:
            stale.append(path)
            if args.write:
                with open(path, "w", encoding="utf-8") as fh:
                    fh.write(wanted)
    if args.check and stale:
        print("out of date (run python -m piezo_sim.config --write): " + ", ".join(stale))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
