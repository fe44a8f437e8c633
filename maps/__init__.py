"""Maps derived from the graph: occupancy, traversability, planning."""
