"""Ground stations: one per drone, its planners, and the plan and fleet files."""
