"""The shipped configurations (vehicles, scenarios, servo map, Zenoh templates), installed as
the package data ``atugv_configs``; found with ``planner.configs.config_dir()``."""
