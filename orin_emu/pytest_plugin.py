"""pytest plugin: latency budgets for emulated Jetson runs (filled in by the simulation work)."""
