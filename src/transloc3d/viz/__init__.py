"""Pictures of what a model does: retrievals, ARF branch weights (matplotlib, to files)."""
