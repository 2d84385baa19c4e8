"""Scorbot-ER IX ACL over RS-232: the dialect (sans-I/O), units, and an asyncio driver.

* :mod:`scorbot_acl.dialect` -- commands, the incremental reply parser, the session.
* :mod:`scorbot_acl.units` -- encoder counts <-> radians from a calibration.
* :mod:`scorbot_acl.driver` -- :class:`ScorbotDriver` over pyserial (docs/acl.md).

This package imports neither ``spp_service`` nor ``sim_backend``.
"""

from scorbot_acl.base import ArmDriver, Fault, JointReading
from scorbot_acl.config import DriverConfig
from scorbot_acl.driver import ScorbotDriver
from scorbot_acl.errors import (
    AclError,
    AclIOError,
    AclTimeout,
    AclValueError,
    ControllerError,
    DriverUnavailable,
)
from scorbot_acl.stats import LinkStats, TickStats
from scorbot_acl.units import DEFAULT_CALIBRATION, AxisCalibration, Calibration

__all__ = [
    "DEFAULT_CALIBRATION",
    "AclError",
    "AclIOError",
    "AclTimeout",
    "AclValueError",
    "ArmDriver",
    "AxisCalibration",
    "Calibration",
    "ControllerError",
    "DriverConfig",
    "DriverUnavailable",
    "Fault",
    "JointReading",
    "LinkStats",
    "ScorbotDriver",
    "TickStats",
]
