"""The planner service over Zenoh: queryables, worker pool, archive."""
