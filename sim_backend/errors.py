"""Errors of ``sim_backend`` (it must not import spp_service, so it has its own base)."""

from __future__ import annotations


class SimError(Exception):
    """Base of every error raised on purpose by sim_backend."""


class SimConfigError(SimError, ValueError):
    """The emulator's configuration or a fault-injection parameter is invalid."""


class SimLinkError(SimError):
    """The pseudo-terminal or its symlink cannot be created or used."""
