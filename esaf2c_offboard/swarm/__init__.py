"""A swarm from one process: N vehicles, a common frame, formation slots and a separation guard (docs/swarm.md)."""
