"""`caliper-cell tiers`: generate the benchmark data tiers from the simulation (sim.tiers)."""
from sim.tiers.cli import register

__all__ = ["register"]
