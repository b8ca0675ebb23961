"""The truth: maps, exact visibility, latency dynamics, robot positions and the tick clock."""
