"""Putting a service together from its config, still without opening anything.

:func:`load_parts` runs the service's preflight
(:func:`spp_service.service.preflight.require_preflight`: every rule a
config must meet lives there, once) and then loads what the service is made
of. :func:`build_service` returns a ready-to-run
:class:`~spp_service.service.app.Service`.
"""

from __future__ import annotations

from dataclasses import replace

from spp_service.model.cell import Cell, load_cell
from spp_service.planner.params import DEFAULT_DELTA_RAD, derive_step_params
from spp_service.planner.step import StepParams
from spp_service.service.acl_arm import AclArm
from spp_service.service.app import Service
from spp_service.service.config import ServiceConfig
from spp_service.service.preflight import require_preflight
from spp_service.service.strategies import StrategyChooser, load_chooser


def step_params(config: ServiceConfig, cell: Cell) -> StepParams:
    """The planner's Δ and h (docs/design.md §4; docs/planner.md).

    Δ is the config's ``planner.delta_rad`` or the planner's default; h is
    ``planner.h_m`` or derived from Δ and the cell's robot (``h = 2 L Δ``).
    Raises ConfigError when Δ needs a joint faster than the robot can move
    in one tick (the preflight refuses such a config first, naming
    ``planner.delta_rad``).
    """
    delta = config.planner.delta_rad or DEFAULT_DELTA_RAD
    params = derive_step_params(cell.robot, tick_s=config.tick.period_s, delta_rad=delta)
    if config.planner.h_m is not None:
        params = replace(params, h_m=config.planner.h_m)
    return params


def load_parts(
    config: ServiceConfig, host: bool = True
) -> tuple[Cell, StrategyChooser, StepParams]:
    """Cell, strategy chooser and step parameters of a config.

    Raises ConfigError listing every problem the preflight finds
    (``field = value: reason``, one a line); ``host=False`` skips the checks
    of this machine's serial device and PKI folder.
    """
    require_preflight(config, host=host)
    cell = load_cell(config.cell.layout)
    chooser = load_chooser(config.planner.strategy_table, cell.name)
    return cell, chooser, step_params(config, cell)


def check_references(config: ServiceConfig, host: bool = True) -> None:
    """Everything :func:`build_service` would check; raises ConfigError."""
    load_parts(config, host)


def build_service(config: ServiceConfig) -> Service:
    """The service of a validated config (opens nothing until ``run``)."""
    cell, chooser, params = load_parts(config)
    return Service(
        config,
        cell,
        chooser,
        lambda: AclArm(config.serial, config.tick.period_s, cell.robot.angles),
        params,
    )
