"""The error hierarchy of ``spp_service``: one base, subclasses by phase.

Every error says what was wrong (the parameter or field and its value), so a
user can fix the input without reading the code.
"""


class SppError(Exception):
    """Base of every error raised on purpose by spp."""


class ConfigError(SppError, ValueError):
    """A configuration, cell file, strategy table or parameter is invalid."""


class PlanningError(SppError):
    """The planner cannot be set up for this task (e.g. a degenerate strategy)."""


class ServiceError(SppError):
    """The live service cannot proceed (Zenoh, journal, driver session)."""
