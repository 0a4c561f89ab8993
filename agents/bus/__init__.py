"""Neighbour buses: Zenoh for real, memory for in-process use."""
