"""The whole run: params.yaml's profiles, the one job graph, its stages, freshness, DVC, resources, reproduction.

The top of the package below the CLI: it may import every other folder, and none imports it.
"""
