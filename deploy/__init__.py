"""Running things: CLI, scenarios, runners, supervisor, coordinator, experiments, benchmarks."""
