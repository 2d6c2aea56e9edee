"""`caliper-cell eval`: regenerate the paper's tables from the benchmark tiers (perception.benchmark)."""
from perception.benchmark.cli import register_eval as register

__all__ = ["register"]
