"""PX4-like simulated vehicles: pure dynamics models and a MAVLink server around them."""

import agents  # noqa: F401  (first: it sets numpy's BLAS threads before numpy loads)
