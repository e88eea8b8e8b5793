"""The one small interface every method implements, and the registry that names them.

A method is a `PolicyModel` (an `nn.Module`) built from a config dataclass and the task's
dimensions. The trainer only calls `loss`; the evaluator only calls `act`. Everything else
(data, schedules, checkpoints, evaluation, energy) is shared, so `baselines/dt.py` holds DT
and nothing else.

The built-in methods register themselves when their modules are imported; any installed
package adds more through the entry-point group `sdmb.methods` (name = method name, value =
its `MethodSpec`), the Python ecosystem's plugin mechanism. docs/ADDING_A_METHOD.md shows how.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import math
import re
import sys
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path
from typing import Any, Callable, ClassVar

import torch
from torch import nn

from sdmb.core.errors import UserError, unknown
from sdmb.core.validation import validate
from sdmb.models.variants import parse as parse_variant


@dataclass(frozen=True)
class Dims:
    """What a model needs to know about a task."""

    state_dim: int
    action_dim: int
    max_episode_steps: int


@dataclass
class Batch:
    """K-step context windows, left-padded; every tensor is on the training device.

    states are normalised with the dataset's statistics, actions are scaled to [-1, 1],
    returns_to_go are divided by the task's return scale; mask is 1 on real steps.
    """

    states: torch.Tensor  # [B, K, state_dim]
    actions: torch.Tensor  # [B, K, action_dim]
    rewards: torch.Tensor  # [B, K]
    returns_to_go: torch.Tensor  # [B, K, 1]
    timesteps: torch.Tensor  # [B, K] long
    mask: torch.Tensor  # [B, K] float

    def to(self, device: torch.device | str) -> "Batch":
        return Batch(**{f.name: getattr(self, f.name).to(device, non_blocking=True) for f in dataclasses.fields(self)})


class PolicyModel(nn.Module):
    """Base class of every method's model.

    Subclasses set `context_length` (K; 1 for BC) and implement `loss` and `act`.
    """

    context_length: int = 1
    uses_returns: bool = True  # conditioned on returns-to-go: evaluated at every target return
    # Table 4's component of each counted layer, by module-path prefix, e.g. {"encoder": "embedding",
    # "layers": "mlp", "policy": "prediction-head"}. Layers it does not match follow sdmb.running.energy's naming
    # convention (top-level `embed*`, `head`, leaves inside `attn` / `mlp` blocks), then "other".
    energy_components: ClassVar[dict[str, str]] = {}

    def loss(self, batch: Batch, progress: float) -> tuple[torch.Tensor, dict[str, float]]:
        """Training loss on a batch and the named terms to log.

        progress is the fraction of training done (0 -> 1), for schedules inside the model
        such as PTNorm's LayerNorm -> BatchNorm blend.
        """
        raise NotImplementedError

    @torch.no_grad()
    def act(
        self,
        states: torch.Tensor,  # [N, K, state_dim]
        actions: torch.Tensor,  # [N, K, action_dim], the current step's action is zeros
        returns_to_go: torch.Tensor,  # [N, K, 1]
        timesteps: torch.Tensor,  # [N, K]
        mask: torch.Tensor,  # [N, K]
    ) -> torch.Tensor:  # [N, action_dim] in [-1, 1]
        """The action for the last step of each context."""
        raise NotImplementedError


@dataclass(frozen=True)
class MethodSpec:
    """A registered method: every fact about it, so that no other module names it.

    How to build and train it, how the reports show it, what its runs cost and which sources its
    training depends on. Every field after `build` has a default, so a plugin's spec stays short.
    """

    name: str
    config_cls: type
    build: Callable[[Any, Dims], PolicyModel]
    spiking: bool = False  # has LIF layers: firing rates are recorded and energy counted in SOPs
    description: str = ""
    display_name: str = ""  # its name in tables and figures ("SDMB w/o entropy"); "": the method name
    order: float = math.inf  # its column in every table and figure, ascending; ties (and inf) alphabetical
    paper_name: str = ""  # its name in paper/reported.csv ("SDMB-noentropy"); "": the paper does not report it
    energy: bool | None = None  # each run gets an energy.json (table 4); None: when it is spiking
    # Seconds per training step measured at a few sizes, as (work, seconds) (sdmb/pipeline/resources.py); ()
    # for an unmeasured method, which costs as `costs_as` does.
    step_seconds: tuple[tuple[float, float], ...] = ()
    costs_as: str = ""  # the measured method whose cost curve stands for this one; "": as PSSA if spiking, else DT
    ablation: str = ""  # the method that is this one without its entropy term (table 3's pair); "": none
    # Repository-relative files its training depends on beyond the shared trainer (DVC reruns only what
    # they touch); () for a plugin, whose package source stands in (`method_sources`).
    sources: tuple[str, ...] = ()

    @property
    def measures_energy(self) -> bool:
        """Whether its runs get an energy.json: `energy` as declared, else whether it spikes."""
        return self.spiking if self.energy is None else self.energy


# ----------------------------------------------------------------------------------------------
# The registry: built-in methods, then plugins found through their entry points

ENTRY_POINT_GROUP = "sdmb.methods"  # public: plugins name it in their pyproject.toml
# Modules that register the built-in methods on import; kept here so the registry is complete
# without importing every model at start-up.
_METHOD_MODULES = ("baselines.bc", "baselines.dt", "baselines.pssa", "sdmb.method.bottleneck")
# A method's name is a path component and a Snakemake wildcard value: keep it plain.
_NAME = re.compile(r"[a-z0-9][a-z0-9_-]*")

_BUILTIN: dict[str, MethodSpec] = {}
_PLUGINS: dict[str, MethodSpec] = {}  # plugin methods once loaded
_builtins_loaded = False
_plugin_entry_points: dict[str, EntryPoint] | None = None  # method name -> entry point, read once


def register(spec: MethodSpec) -> MethodSpec:
    """Add a built-in method (its module calls this on import). Plugins use an entry point instead."""
    if not _NAME.fullmatch(spec.name):
        raise ValueError(f"method name '{spec.name}' must be lowercase letters, digits, '-' and '_'")
    if _BUILTIN.get(spec.name, spec) is not spec:
        raise ValueError(f"two built-in methods are named '{spec.name}'")
    _BUILTIN[spec.name] = spec
    return spec


def _load_builtins() -> None:
    global _builtins_loaded
    if _builtins_loaded:
        return
    for module in _METHOD_MODULES:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as error:  # a method still being written is simply absent
            if error.name != module:
                raise
    _builtins_loaded = True


def _package(entry_point: EntryPoint) -> str:
    """The installed distribution that declares the entry point, as pip names it."""
    dist = getattr(entry_point, "dist", None)
    return dist.name if dist is not None else "an unknown package"


def _describe(entry_point: EntryPoint) -> str:
    return f"entry point '{entry_point.name} = {entry_point.value}' in group '{ENTRY_POINT_GROUP}'"


def plugin_entry_points() -> dict[str, EntryPoint]:
    """Every installed plugin method by name, checked for clashes but not imported.

    A name that a built-in method or another package already uses stops everything (which one
    would run is ambiguous); a plugin that fails to import stops only what needs it (`_load_plugin`).
    """
    global _plugin_entry_points
    if _plugin_entry_points is not None:
        return _plugin_entry_points
    _load_builtins()
    found: dict[str, EntryPoint] = {}
    for entry_point in entry_points(group=ENTRY_POINT_GROUP):
        name, package = entry_point.name, _package(entry_point)
        if not _NAME.fullmatch(name):
            raise UserError(f"the sdmb plugin package '{package}' names a method '{name}' ({_describe(entry_point)}), "
                            "but method names may hold only lowercase letters, digits, '-' and '_': rename the entry point.")
        if name in _BUILTIN:
            raise UserError(f"the sdmb plugin package '{package}' registers the method name '{name}' "
                            f"({_describe(entry_point)}), which is a built-in method: rename its entry point "
                            f"or uninstall it (`pip uninstall {package}`).")
        if name in found:
            other = found[name]
            raise UserError(f"two sdmb plugin packages register the method name '{name}': '{_package(other)}' "
                            f"({_describe(other)}) and '{package}' ({_describe(entry_point)}); "
                            "uninstall one of them or rename its entry point.")
        found[name] = entry_point
    _plugin_entry_points = found
    return found


def _load_plugin(name: str) -> MethodSpec:
    entry_point = plugin_entry_points()[name]
    package = _package(entry_point)
    try:
        spec = entry_point.load()
    except Exception as error:  # anything the plugin's import raises: name the package, not our frames
        raise UserError(f"the sdmb plugin package '{package}' failed to load its method '{name}' "
                        f"({_describe(entry_point)}) with {type(error).__name__}: {error}; fix the package "
                        f"or uninstall it (`pip uninstall {package}`).") from error
    if not isinstance(spec, MethodSpec):
        raise UserError(f"the sdmb plugin package '{package}' points its method '{name}' ({_describe(entry_point)}) "
                        f"at a {type(spec).__name__}, not at an sdmb.models.methods.MethodSpec: point it at the MethodSpec.")
    if spec.name != name:
        raise UserError(f"the sdmb plugin package '{package}' names its entry point '{name}' but its MethodSpec "
                        f"'{spec.name}' ({_describe(entry_point)}): give both the same name.")
    _PLUGINS[name] = spec
    return spec


def available_methods() -> list[str]:
    """Every method name, built-in and plugin, without importing any plugin."""
    _load_builtins()
    return sorted({*_BUILTIN, *plugin_entry_points()})


def get_method(name: str) -> MethodSpec:
    """The method's spec; a plugin method's package is imported on first use.

    A variant (`sdmb@beta=0.1`, sdmb/models/variants.py) is built by its base method: its spec is the base's.
    Every installed plugin's name is checked first, so a clash stops even a built-in method's run.
    """
    name = parse_variant(name).base
    plugins = plugin_entry_points()
    if name in _BUILTIN:
        return _BUILTIN[name]
    if name in _PLUGINS:
        return _PLUGINS[name]
    if name in plugins:
        return _load_plugin(name)
    raise unknown("method", name, available_methods(),
                  f", or install the package that provides it (entry-point group '{ENTRY_POINT_GROUP}')")


def registered(name: str) -> MethodSpec | None:
    """The spec registered under exactly this name (a variant is not its base), or None.

    For the reports, which show whatever runs lie on disk: one may name a method no longer installed.
    """
    _load_builtins()
    if name in _BUILTIN or name in _PLUGINS:
        return _BUILTIN.get(name) or _PLUGINS[name]
    return _load_plugin(name) if name in plugin_entry_points() else None


def builtin_methods() -> list[MethodSpec]:
    """The built-in methods in their table order."""
    _load_builtins()
    return sorted(_BUILTIN.values(), key=lambda spec: (spec.order, spec.name))


def method_origin(name: str) -> str:
    """'built-in', or the plugin's package and version, for `sdmb methods`."""
    entry_point = plugin_entry_points().get(name)
    if entry_point is None:
        return "built-in"
    dist = getattr(entry_point, "dist", None)
    return f"{dist.name} {dist.version}" if dist is not None else "plugin"


def plugin_source(name: str) -> Path:
    """The source of a plugin method: the top-level package (folder) or module its entry point names.

    Found without importing it; `method_sources` makes the method's training stage depend on it.
    """
    top = plugin_entry_points()[name].module.partition(".")[0]
    spec = importlib.util.find_spec(top)
    if spec is None or spec.origin is None:
        raise UserError(f"the sdmb plugin method '{name}' names the module '{top}', which is not importable: "
                        f"reinstall the package that provides it.")
    origin = Path(spec.origin).resolve()
    return origin.parent if spec.submodule_search_locations else origin


def method_sources(name: str) -> list[str]:
    """The files a method's training depends on beyond the shared trainer, for DVC and the freshness stamps.

    A built-in method's are its spec's `sources`; a plugin's, its package source (relative when
    inside the repository, else absolute: an external dependency) and, if it spikes, the spiking layers.
    """
    spec = get_method(name)  # a variant's are its base method's
    if spec.name in _BUILTIN:
        return list(spec.sources)
    source, root = plugin_source(spec.name), Path.cwd().resolve()
    source = source.relative_to(root) if source.is_relative_to(root) else source
    return [source.as_posix(), *(["sdmb/models/spiking.py"] if spec.spiking else [])]


def build_config(spec: MethodSpec, params: dict[str, Any]):
    """The method's config dataclass from params.yaml values, refusing unknown keys."""
    return validate(spec.config_cls, params, f"methods.{spec.name}.model")
