"""GUI panels that the studio server mounts beside its own tabs (each draws one concern)."""
