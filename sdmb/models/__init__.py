"""What a method is: the registry (MethodSpec), variant names, spiking layers and the helpers models share.

Imports only sdmb.core; the methods themselves (baselines/, sdmb/method/) build on it.
"""
