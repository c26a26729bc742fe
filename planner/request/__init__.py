"""Plan requests: their tables, parsing, feasibility checks, work bounds and the shipped configurations."""
