"""The synthetic CALIPER benchmark: on-disk layout (LAYOUT.md), dataset reader, TV1 onboarding,
the Sec. 5 evaluation protocol, reports. Reads only files; never imports sim/ or mujoco."""
from perception.benchmark.dataset import BenchmarkDataset
from perception.benchmark.layout import FORMAT, FORMAT_VERSION, LayoutError
from perception.benchmark.metrics import greedy_match, mcnemar, mcnemar_exact, separability_matrix

__all__ = ["BenchmarkDataset", "FORMAT", "FORMAT_VERSION", "LayoutError", "greedy_match", "mcnemar",
           "mcnemar_exact", "separability_matrix"]
