"""Simulation workers: LIBERO episodes driven by an action server."""
