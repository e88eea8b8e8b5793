"""An example sdmb-bench plugin: the method `spiking-mlp`.

sdmb finds `SPIKING_MLP` through the entry point in pyproject.toml (group `sdmb.methods`);
nothing in the harness names this package. docs/ADDING_A_METHOD.md walks through it.
"""

from sdmb.models.methods import MethodSpec
from sdmb_plugin_example.model import SpikingMLPConfig, SpikingMLPPolicy

SPIKING_MLP = MethodSpec(
    name="spiking-mlp",  # the entry point's name must be the same
    config_cls=SpikingMLPConfig,  # params.yaml's methods.spiking-mlp.model, checked key by key
    build=SpikingMLPPolicy,  # build(config, dims) -> PolicyModel
    spiking=True,  # firing rates are recorded at every evaluation; `sdmb energy` counts its SOPs
    description="example plugin: spiking MLP on [s_t, R_t] (LIF neurons, T time steps)",
)

__all__ = ["SPIKING_MLP", "SpikingMLPConfig", "SpikingMLPPolicy"]
