"""The servo gateway: its core state machine, its Zenoh wiring and command line."""
