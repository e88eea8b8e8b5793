"""sdmb-bench: a reproducibility harness for Spiking Decision Making Bottleneck offline RL."""

__version__ = "0.1.0"
