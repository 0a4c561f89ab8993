"""PX4-like simulated vehicles: pure dynamics models and (later) a MAVLink server around them."""
