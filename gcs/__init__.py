"""The ground side: fleet launch and supervision, fleet commands, the dashboard, the offline
simulator and the run metrics."""
