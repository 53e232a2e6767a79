"""Reusable network blocks (ECA, external attention, NetVLAD, GeM), independent of any model."""
