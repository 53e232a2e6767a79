"""Small shared helpers (atomic file writes) used by every stage."""
