"""Where the data come from: the task registry, environments, behaviour policies, datasets and their sources.

Imports only sdmb.core.
"""
