"""The ground side: fleet launch and supervision, fleet commands, the dashboard, the offline
simulator and the run metrics."""

import agents  # noqa: F401  (first: it sets numpy's BLAS threads before numpy loads)
