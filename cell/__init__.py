"""The pick-and-point cell: state machine, configuration, CLI, driver wiring, records."""
