"""Run the paper scenario in process and print its metrics (no ROS needed).

    python -m piezo_sim.simulate --config config/paper.yaml [--json] [--steps N]
        [--namespace /x] [--set controller.k_p=6000 --set plant.b=2500 ...]

The loop is ``piezo_sim.core.loop.run``: the very sampled-data loop the lockstep ROS graph runs.
Each node gets the values of the parameter file that the node would get in ``--namespace``
(the matcher of ``piezo_control.interfaces.params_files``, the one the nodes use). Exit code 0 on
success, 2 on a bad configuration (one line naming the parameter and the rule).
"""

from __future__ import annotations

import argparse
import json
import sys

import yaml

from piezo_control.core.metrics import format_table, meets_paper
from piezo_control.core.params import ParamError
from piezo_control.core.schemas import CONTROLLER, TRAJECTORY
from piezo_control.interfaces import params_files
from piezo_sim.core.loop import Config, run
from piezo_sim.core.schema import PLANT

_SCHEMAS = {"plant": PLANT, "controller": CONTROLLER, "trajectory": TRAJECTORY}


def file_values(config_path: str, namespace: str = "") -> dict:
    """Node key -> validated values a parameter file gives each node in ``namespace``."""
    try:
        return {key: params_files.load_schema_values(schema, config_path, namespace)
                for key, schema in _SCHEMAS.items()}
    except ParamError as exc:
        if exc.name != "params_file":
            raise
        raise ParamError("--config", config_path, exc.rule) from None


def load(config_path: str | None, overrides: list, namespace: str = "") -> Config:
    """Config from a parameter file (or the defaults) with ``node.name=value`` overrides."""
    values = (file_values(config_path, namespace) if config_path
              else {key: s.defaults() for key, s in _SCHEMAS.items()})
    for item in overrides:
        target, sep, text = item.partition("=")
        node, dot, name = target.partition(".")
        if not sep or not dot or node not in _SCHEMAS:
            raise ParamError("--set", item, "must be NODE.NAME=VALUE with NODE one of "
                             + ", ".join(_SCHEMAS))
        value = yaml.safe_load(text)
        if isinstance(value, str):  # YAML 1.1 reads "1e8" as a string; a user means a number
            try:
                value = float(value)
            except ValueError:
                pass
        values[node][name] = value
    return Config.from_values(values["plant"], values["controller"], values["trajectory"])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=None,
                        help="ROS parameter file (default: the schemas' defaults = config/paper.yaml)")
    parser.add_argument("--steps", type=int, default=None, help="samples to run (default: whole trajectory)")
    parser.add_argument("--set", action="append", default=[], metavar="NODE.NAME=VALUE",
                        help="override one parameter (NODE: plant, controller, trajectory)")
    parser.add_argument("--namespace", default="",
                        help="the nodes' namespace, for the file's sections (default: root)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    try:
        config = load(args.config, args.set, args.namespace)
        result = run(config, steps=args.steps)
    except ParamError as exc:
        print(f"piezo_sim.simulate: invalid parameter {exc}", file=sys.stderr)
        return 2
    m = result.metrics
    if args.json:
        print(json.dumps(m, sort_keys=True))
    else:
        print(format_table(m))
        print(f"{m['steps']} samples in {m['wall_time_s']:.3f} s wall "
              f"({m['real_time_factor']:.1f}x real time)")
    return 0 if meets_paper(m) or args.json else 1


if __name__ == "__main__":
    sys.exit(main())
