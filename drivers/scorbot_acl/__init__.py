"""Scorbot-ER IX ACL over RS-232: the dialect (sans-I/O), units, and an asyncio driver.

* :mod:`scorbot_acl.dialect` -- commands, the incremental reply parser, the session
  and its state, fault classification, strict LISTPV reading.
* :mod:`scorbot_acl.ring` -- the ring of waypoint slots (which axes a tick sends).
* :mod:`scorbot_acl.units` -- encoder counts <-> radians from a calibration.
* :mod:`scorbot_acl.driver` -- :class:`ScorbotDriver` over pyserial (docs/acl.md).

This package imports neither ``spp_service`` nor ``sim_backend``.
"""

from scorbot_acl.base import LATCHING_KINDS, ArmDriver, Fault, FaultKind, JointReading
from scorbot_acl.config import DriverConfig
from scorbot_acl.dialect import SessionState
from scorbot_acl.driver import AbortReport, ScorbotDriver
from scorbot_acl.errors import (
    AclAborted,
    AclError,
    AclIOError,
    AclTimeout,
    AclValueError,
    ArmFaulted,
    ControllerError,
    DriverUnavailable,
    ErrorKind,
    WaypointGap,
)
from scorbot_acl.stats import LinkStats, TickStats
from scorbot_acl.units import DEFAULT_CALIBRATION, AxisCalibration, Calibration

__all__ = [
    "DEFAULT_CALIBRATION",
    "LATCHING_KINDS",
    "AbortReport",
    "AclAborted",
    "AclError",
    "AclIOError",
    "AclTimeout",
    "AclValueError",
    "ArmDriver",
    "ArmFaulted",
    "AxisCalibration",
    "Calibration",
    "ControllerError",
    "DriverConfig",
    "DriverUnavailable",
    "ErrorKind",
    "Fault",
    "FaultKind",
    "JointReading",
    "LinkStats",
    "ScorbotDriver",
    "SessionState",
    "TickStats",
    "WaypointGap",
]
