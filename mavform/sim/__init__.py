"""The fast co-simulation: simulator and stations in one process or sharded, the demo, faults."""
