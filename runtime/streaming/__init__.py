"""Streaming a plan: schedule, tick loop and clocks, pre-flight, replanning, the world as last heard, goto."""
