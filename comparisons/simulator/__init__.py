"""The simulator: scenarios (TOML), world generation, a path-following robot and its sensor.

    scenario = load_scenario("arena")          # or a path to a .toml file
    log = simulate(scenario, np.random.default_rng(1))
    log = default_log(seed=1)                  # the arena: `slam-compare run`'s default log
"""

from .scenario import (
    SCENARIO_DIR,
    RandomLayout,
    Scenario,
    load_scenario,
    parse_scenario,
    scenario_names,
)
from .simulate import default_log, simulate, simulate_seeded

__all__ = ["SCENARIO_DIR", "RandomLayout", "Scenario", "default_log", "load_scenario",
           "parse_scenario", "scenario_names", "simulate", "simulate_seeded"]
