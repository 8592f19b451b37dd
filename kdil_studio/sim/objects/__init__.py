"""sim/objects."""
