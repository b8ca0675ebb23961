"""Scenarios: the strict TOML schema, plug-in planners, and building a team from a scenario."""
