"""The paper's method: SDMB (bottleneck.py) on PSSA's backbone, and its information estimator.

Imports sdmb.core, sdmb.models and baselines (PSSA, the backbone SDMB extends).
"""
