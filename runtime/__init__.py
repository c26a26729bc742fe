"""ATUGV runtime over Eclipse Zenoh: planner service, streamer, agents, simulator, demo."""
