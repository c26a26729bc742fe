"""The planner's command lines: plan, regions, export, verify."""
