"""The core's error for a parameter out of its range, shared by world/ and agents/.

A parameter dataclass (LatencyParams, PlannerParams, LPFConfig, ...) checks its fields once, when
it is built, and raises ParamError naming the field and what it must be; so does a function given
an option it does not know (a policy's or a backend's name). It is a ValueError, so a caller that
catches ValueError keeps working; deploy/ validates scenarios first and names the TOML key instead
(deploy.scenario.config.ScenarioError). The other packages keep their own: comms' BadMessage and
EndpointError, world.maps' MapError.
"""

from __future__ import annotations


class ParamError(ValueError):
    """A parameter is out of its range; the message names it and what was expected."""
