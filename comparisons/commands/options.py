"""The command line's numeric options and their schema types, one table for every command.

``comparisons.cli`` checks every option a command has against this table before the command
runs, so ``--seed -1`` or ``--particles 0`` get the same one-line error (naming the option, exit
status 2) in ``run``, ``simulate``, ``bench``, ``validate-ekf`` and ``sweep``, by the same rule
as the configuration files.
"""

from __future__ import annotations

import argparse
from typing import Annotated, Any

from pydantic import Field


def option_types() -> dict[str, Any]:
    """argparse destination -> annotated type (pydantic), from the schemas of the inputs."""
    from comparisons.perturb import PerturbSettings
    from estimators.fields import Count, Seed
    from estimators.params import FastSLAMParams

    def of(info: Any) -> Any:
        return Annotated[info.annotation, *info.metadata]

    perturb = PerturbSettings.model_fields
    return {
        "seed": Seed, "scenario_seed": Seed,
        "robot": Annotated[int, Field(ge=1, le=1000)],
        "particles": of(FastSLAMParams.model_fields["particles"]),
        "clutter": of(perturb["clutter_rate"]),
        "detection_probability": of(perturb["detection_probability"]),
        "noise_scale": of(perturb["noise_scale"]),
        "repeat": Annotated[Count, Field(le=1000)],
        "workers": Annotated[Count, Field(le=1024)],
        "seeds": Annotated[Count, Field(le=10_000)],
        "steps": Annotated[Count, Field(le=100_000)],
    }


def check_options(args: argparse.Namespace) -> None:
    """Every numeric option the command was given, against its type (lists element-wise)."""
    from comparisons.schema import check_value

    for name, kind in option_types().items():
        value = getattr(args, name, None)
        if value is None:
            continue
        for v in value if isinstance(value, list) else [value]:
            check_value(kind, v, getattr(args, "command", None) or "command line",
                        "--" + name.replace("_", "-"))
