"""The seed paper's controller as pure numpy functions.

Nothing in this package touches a clock, a socket or a logger: arrays in, arrays out, so the
offline simulator and the live agent call exactly the same code. Equation numbers refer to the
seed paper (Trujillo et al., *Hierarchical task-based formation control and collision avoidance
of UAVs in finite time*).
"""
