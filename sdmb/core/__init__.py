"""The floor every folder stands on: errors, files, hashes and trust, the tree's layout, the settings' schema.

It imports nothing else of sdmb; everything else may import it.
"""
