"""The project's exception tree.

::

    HopperError
     +-- ConfigError        a config, course file or CLI value is invalid (names file, field, value)
     +-- DecodeError        a wire message is malformed (names the field)
     +-- PlanningError      the planner could not produce a plan
"""

from __future__ import annotations

from typing import Any


class HopperError(Exception):
    """Base class of every error this project raises on purpose."""


class ConfigError(HopperError, ValueError):
    """Invalid configuration value.

    :param field: dotted path of the offending field, e.g. ``states.staging.kp``.
    :param problem: what is wrong, in words.
    :param value: the offending value (``...`` when there is none, e.g. a missing field).
    :param source: file name or ``"cli"``.
    """

    def __init__(self, field: str, problem: str, value: Any = ..., source: str | None = None) -> None:
        self.field = field
        self.problem = problem
        self.value = value
        self.source = source
        where = f"{source}: " if source else ""
        got = "" if value is ... else f" (got {value!r})"
        super().__init__(f"{where}{field}: {problem}{got}")

    def with_source(self, source: str) -> ConfigError:
        return ConfigError(self.field, self.problem, self.value, source)


class DecodeError(HopperError, ValueError):
    """A wire payload does not decode to a valid message.

    :param field: the field at fault (``"<payload>"`` for the envelope itself).
    """

    def __init__(self, field: str, problem: str) -> None:
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")


class PlanningError(HopperError):
    """The planner failed to produce a plan."""
