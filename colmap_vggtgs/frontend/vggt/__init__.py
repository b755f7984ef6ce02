"""VGGT network (checkpoint-compatible re-implementation)."""
