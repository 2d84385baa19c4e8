"""An emulated Scorbot ACL controller on a pseudo-terminal (docs/design.md §7).

* :mod:`sim_backend.controller` -- the controller as a pure state machine.
* :mod:`sim_backend.motion` -- queued linear joint moves with speed limits.
* :mod:`sim_backend.pty_controller` -- :class:`SimController`: the pty, line
  pacing at the configured baud, fault injection.
* :mod:`sim_backend.faults` -- byte-level faults (split, delay, drop, garble, mute).

May import ``scorbot_acl`` (units), never ``spp_service``.
"""

from sim_backend.config import SimConfig
from sim_backend.controller import ControllerModel, TraceEvent
from sim_backend.errors import SimConfigError, SimError, SimLinkError
from sim_backend.faults import LineFaults
from sim_backend.pty_controller import SimController

__all__ = [
    "ControllerModel",
    "LineFaults",
    "SimConfig",
    "SimConfigError",
    "SimController",
    "SimError",
    "SimLinkError",
    "TraceEvent",
]
