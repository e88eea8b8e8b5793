"""One job's work: sample trajectories, train, checkpoint, evaluate, count energy, on the device at hand.

Imports sdmb.core, sdmb.data, sdmb.models and the methods (baselines/, sdmb/method/).
"""
