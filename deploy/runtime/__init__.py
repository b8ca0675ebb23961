"""Running a scenario: in-process, or as supervised processes over Zenoh on one or many hosts."""
