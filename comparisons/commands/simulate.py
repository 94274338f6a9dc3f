"""``slam-compare simulate``: generate a log of a scenario in the project's own format.

``--out`` is checked before the simulation (:func:`comparisons.output.prepare_output`) and the
log is written into a temporary folder that replaces ``--out`` only when it is complete
(:func:`comparisons.output.output_folder`): an earlier simulated log there is replaced whole, an
interrupted run leaves it as it was, and a non-empty folder of anything else is refused.
"""

from __future__ import annotations

import argparse
import time

from comparisons.errors import InputError
from comparisons.logs.native import write_native
from comparisons.output import output_folder, prepare_output
from comparisons.simulator import load_scenario, scenario_names, simulate_seeded
from comparisons.simulator.scenario import DEFAULT_SCENARIO


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default=DEFAULT_SCENARIO, metavar="NAME|FILE.toml",
                        help="a shipped scenario (%(default)s by default; see --list) or a TOML "
                             "file (copy one from data/scenarios/ and edit it)")
    parser.add_argument("--seed", type=int, default=1,
                        help="seed of the one random generator (default %(default)s): the same "
                             "scenario and seed give byte-identical files")
    parser.add_argument("--out", metavar="DIR", help="folder to write the log into")
    parser.add_argument("--list", action="store_true", help="list the shipped scenarios and exit")


def main(args: argparse.Namespace) -> int:
    if args.list:
        for name in scenario_names():
            print(f"{name:10s} {load_scenario(name).description}")
        return 0
    if not args.out:
        raise InputError("simulate: --out DIR is required")
    seed = args.seed  # checked by the CLI against its schema type (commands/options.py)
    # before the scenario is read or anything simulated
    prepare_output(args.out, "--out", command="simulate")
    scenario = load_scenario(args.scenario)
    t0 = time.perf_counter()
    log = simulate_seeded(scenario, seed)
    with output_folder(args.out, "--out", command="simulate") as tmp:
        write_native(log, tmp)
    folder = args.out
    seconds = time.perf_counter() - t0
    info = log.info
    print(f"{folder}: scenario {scenario.name}, seed {seed}: {log.num_steps} steps, "
          f"{log.num_observations} observations ({info['true_detections']} of landmarks, "
          f"{info['clutter']} clutter, {info['missed_detections']} missed), "
          f"{len(log.landmarks)} landmarks, {log.length_unit} ({seconds:.2f} s)")
    return 0
