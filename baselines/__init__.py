"""The baselines the paper compares against, each a `PolicyModel` registered in `sdmb.models.methods`.

    bc    behaviour cloning (CORL's any_percent_bc)               baselines/bc.py
    dt    Decision Transformer (Chen et al. 2021, `gym/`)          baselines/dt.py
    pssa  DSFormer's spiking transformer (Huang et al. CVPR 2025)  baselines/pssa.py

Importing a module registers its method; `sdmb.models.methods` imports them on demand.
"""
