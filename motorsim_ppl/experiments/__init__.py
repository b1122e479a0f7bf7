"""Experiments on top of the library: the demo, exact-vs-SMC comparisons, the paper reproduction, sweeps."""
