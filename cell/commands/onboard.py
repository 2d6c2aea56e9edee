"""`caliper-cell onboard`: build an inventory from onboarding data (perception.benchmark)."""
from perception.benchmark.cli import register_onboard as register

__all__ = ["register"]
