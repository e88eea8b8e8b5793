"""Theoretical inference energy (paper eq. 14, tables 4 and 5): MACs, SOPs and µJ per action.

    E = E_MAC * #MAC + E_AC * #SOP,   E_MAC = 4.6 pJ, E_AC = 0.9 pJ (45 nm, Horowitz 2014)

    OperationCounter   context manager: per-layer dense ops and triggered synaptic ops, from hooks
    measure_energy     counts, energy per component, table 5's analytic counts and their agreement
    analytic_counts    table 5's formulas of D, N, T and the measured firing rates
    collect_contexts   the context windows `model.act` sees during an evaluation rollout

A layer whose input is spikes (every value in {0, 1}) costs one accumulate per nonzero input
times its fan-out (#SOP = sum_i s_i c_i, eq. 14 = firing rate x T x its dense ops); any other
layer costs one MAC per dense multiply-accumulate. Counts are averaged per inference step: one
policy call for one environment, i.e. one forward of the model's whole context (DT: the 3K
tokens; PSSA/SDMB: the K tokens over T time steps), which is table 5's "token sequence of N".
Norm layers, residual additions, activations, the mean over T and embedding-table lookups are
not counted, as in the paper. docs/ENERGY.md gives the method and the reading of table 5.
"""

from __future__ import annotations

import contextlib
import random
from dataclasses import dataclass
from typing import Any, Iterator, Mapping

import torch
from torch import nn

from baselines.dt import CausalSelfAttention, DecisionTransformer
from baselines.pssa import PSSA, PositionalSpikingAttention
from sdmb.core.errors import UserError
from sdmb.core.schema import Energy
from sdmb.data.tasks import Task
from sdmb.models.methods import PolicyModel
from sdmb.models.spiking import FiringRateRecorder, PTNorm, lif_layers
from sdmb.running.evaluation import EvalSettings, rollout
from sdmb.running.trajectories import Normalization

DEFAULTS = Energy()  # params.yaml `energy`'s defaults (sdmb/core/schema.py): 45 nm, Horowitz 2014
E_MAC_PJ, E_AC_PJ = DEFAULTS.e_mac_pj, DEFAULTS.e_ac_pj
COMPONENTS = ("embedding", "self-attention", "mlp", "prediction-head")  # table 4's rows, then "total"
AGREEMENT_TOLERANCE = 1e-6  # relative: counter and formulas see the same spikes, so only rounding differs

# Table 5's rows, in its order; "f_qkv_gating" (PSSA's K*V and Q*attn) is not in the table.
ROWS = ("embedding", "qkv", "f_qkv", "f_qkv_gating", "attn_linear", "mlp_linear1", "mlp_linear2", "prediction_head")
ROW_COMPONENT = {
    "embedding": "embedding", "qkv": "self-attention", "f_qkv": "self-attention", "f_qkv_gating": "self-attention",
    "attn_linear": "self-attention", "mlp_linear1": "mlp", "mlp_linear2": "mlp", "prediction_head": "prediction-head",
}
# Leaf module names (DT's | PSSA's) -> table 5 row, inside an `attn` or `mlp` block or at the top.
_ATTN_LEAVES = {"c_attn": "qkv", "qkv": "qkv", "c_proj": "attn_linear", "proj": "attn_linear",
                "f(Q,K,V)": "f_qkv", "k*v": "f_qkv_gating", "q*attn": "f_qkv_gating"}
_MLP_LEAVES = {"c_fc": "mlp_linear1", "fc1": "mlp_linear1", "c_proj": "mlp_linear2", "fc2": "mlp_linear2"}
_HEAD_LEAVES = {"predict_action", "head"}


def classify(name: str, declared: Mapping[str, str] | None = None) -> tuple[str, str]:
    """(component, table-5 row) of a counted operation from its module path; unknown -> ("other", name).

    `declared` is the model's `energy_components` ({module-path prefix: component}, longest
    prefix first): it decides the component of the layers it names, before the naming convention.
    """
    component, row = _by_convention(name)
    for prefix in sorted(declared or {}, key=len, reverse=True):
        if name == prefix or name.startswith(prefix + "."):
            if declared[prefix] not in COMPONENTS:
                raise UserError(f"the model's energy_components maps '{prefix}' to '{declared[prefix]}', which is "
                                f"not a component of table 4: use one of {', '.join(COMPONENTS)}.")
            return declared[prefix], row
    return component, row


def _by_convention(name: str) -> tuple[str, str]:
    parts = name.split(".")
    leaf = parts[-1]
    if len(parts) == 1 and leaf.startswith("embed"):
        return "embedding", "embedding"
    if len(parts) == 1 and leaf in _HEAD_LEAVES:
        return "prediction-head", "prediction_head"
    if "attn" in parts[:-1] and leaf in _ATTN_LEAVES:
        return "self-attention", _ATTN_LEAVES[leaf]
    if "mlp" in parts[:-1] and leaf in _MLP_LEAVES:
        return "mlp", _MLP_LEAVES[leaf]
    return "other", name


def is_binary(x: torch.Tensor) -> bool:
    """True when every value is 0 or 1: the tensor can be a spike tensor."""
    return bool(torch.logical_or(x == 0, x == 1).all())


# ----------------------------------------------------------------------------------------------
# The counter


@dataclass
class OpCount:
    """One operation's totals over every call (not yet per inference).

    dense: the multiply-accumulates a dense evaluation performs. triggered: the accumulates the
    nonzero entries of the spike operand trigger (nonzero x fan-out). The operation costs
    `triggered` SOPs if its spike operand was binary on every call (and the model has LIF
    layers), else `dense` MACs: one real-valued call makes the whole layer a MAC layer.
    """

    kind: str  # "linear", "attention" (DT's QK^T, AV, scale, softmax), "positional" (PSSA's P (K*V)), "gate"
    dense: int = 0
    triggered: int = 0
    nonzero: int = 0  # nonzero entries of the spike operand, and its elements: its firing rate
    elements: int = 0
    binary: bool = True
    calls: int = 0

    def add(self, dense: int, operand: torch.Tensor | None, fan_out: int) -> None:
        self.calls += 1
        self.dense += dense
        if operand is None:  # a real-valued operation by construction (DT's attention)
            self.binary = False
            return
        self.binary = self.binary and is_binary(operand)
        nonzero = int(torch.count_nonzero(operand))
        self.nonzero += nonzero
        self.elements += operand.numel()
        self.triggered += nonzero * fan_out

    def is_spiking(self, model_spikes: bool) -> bool:
        return model_spikes and self.binary


class OperationCounter:
    """Per-operation dense and triggered ops of every forward run inside the context.

        with OperationCounter(model) as counter:
            model.act(...)
        counter.ops  # {name: OpCount}

    Hooks: every nn.Linear; DT's CausalSelfAttention (QK^T and AV from shapes: the attention
    function is real-valued); PSSA's PositionalSpikingAttention, whose attention function is
    computed from the spikes its q_lif, k_lif and v_lif emit (read by hooks on those LIFs).
    Modules that run but carry no counted ops (norms, embedding lookups, and any other module with
    weights of its own, which no rule here counts) are listed in `ignored`.
    """

    def __init__(self, model: nn.Module):
        self.model = model
        self.model_spikes = bool(lif_layers(model))  # binary inputs of a model without LIFs are not spikes
        self.ops: dict[str, OpCount] = {}
        self.ignored: dict[str, str] = {}
        self._handles: list = []

    def _op(self, name: str, kind: str) -> OpCount:
        return self.ops.setdefault(name, OpCount(kind))

    def _linear_hook(self, name: str):
        def hook(module: nn.Linear, inputs, _output):
            x = inputs[0]
            rows = x.numel() // module.in_features
            self._op(name, "linear").add(rows * module.in_features * module.out_features, x, module.out_features)

        return hook

    def _dt_attention_hook(self, name: str):
        def hook(module: CausalSelfAttention, inputs, _output):
            B, L, D = inputs[0].shape
            H = module.n_head
            # QK^T and AV: B H L^2 (D/H) each; scale L^2 and softmax 2 L^2 per head: table 5's (2D + 3) N^2
            self._op(f"{name}.f(Q,K,V)", "attention").add(B * (2 * L * L * D + 3 * H * L * L), None, 0)

        return hook

    def _pssa_attention_hooks(self, name: str, module: PositionalSpikingAttention) -> list:
        spikes: dict[str, torch.Tensor] = {}
        keep = lambda key: (lambda _m, _i, out: spikes.__setitem__(key, out))  # noqa: E731

        def hook(_module, _inputs, _output):
            q, k, v = spikes.pop("q"), spikes.pop("k"), spikes.pop("v")  # [T, B, L, D] each
            T, B, L, D = k.shape
            kv = k * v
            # attn_i = sum_j P_ij (K_j * V_j): a spike of K*V at (j, d) reaches all L queries i (dense P, as table 5)
            self._op(f"{name}.f(Q,K,V)", "positional").add(T * B * L * L * D, kv, L)
            # Hadamard products with a spike operand: one accumulate per spike of the gating operand
            self._op(f"{name}.k*v", "gate").add(T * B * L * D, k, 1)
            self._op(f"{name}.q*attn", "gate").add(T * B * L * D, q, 1)

        return [
            module.q_lif.register_forward_hook(keep("q")),
            module.k_lif.register_forward_hook(keep("k")),
            module.v_lif.register_forward_hook(keep("v")),
            module.register_forward_hook(hook),
        ]

    def _ignore_hook(self, name: str, why: str):
        def hook(*_):
            self.ignored[name] = why

        return hook

    def __enter__(self) -> "OperationCounter":
        for name, module in self.model.named_modules():
            if isinstance(module, nn.Linear):
                self._handles.append(module.register_forward_hook(self._linear_hook(name)))
            elif isinstance(module, CausalSelfAttention):
                self._handles.append(module.register_forward_hook(self._dt_attention_hook(name)))
            elif isinstance(module, PositionalSpikingAttention):
                self._handles += self._pssa_attention_hooks(name, module)
            elif isinstance(module, (nn.LayerNorm, PTNorm, nn.BatchNorm1d)):
                self._handles.append(module.register_forward_hook(self._ignore_hook(name, "norm: not counted (paper)")))
            elif isinstance(module, nn.Embedding):
                self._handles.append(module.register_forward_hook(self._ignore_hook(name, "table lookup: no arithmetic")))
            elif any(True for _ in module.parameters(recurse=False)):  # a plugin's Conv1d, a custom weight: say so
                why = f"no counting rule for {type(module).__name__}: its operations are not in the counts"
                self._handles.append(module.register_forward_hook(self._ignore_hook(name, why)))
        return self

    def __exit__(self, *exc) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles = []


# ----------------------------------------------------------------------------------------------
# Table 5's analytic counts


def _symbols(model: nn.Module, context_length: int) -> dict[str, int]:
    if isinstance(model, DecisionTransformer):
        c = model.config
        source = model.embed_return.in_features + model.embed_state.in_features + model.embed_action.in_features
        return {"D": c.embed_dim, "N": 3 * context_length, "K": context_length, "T": 1, "D_src": source,
                "D_tgt": model.predict_action.out_features, "layers": c.n_layer, "heads": c.n_head, "mlp_ratio": c.mlp_ratio}
    c = model.config
    return {"D": c.embed_dim, "N": context_length, "K": context_length, "T": c.time_steps,
            "D_src": model.embed.in_features, "D_tgt": model.head.out_features, "layers": c.n_layer, "mlp_ratio": c.mlp_ratio}


def analytic_counts(model: nn.Module, context_length: int, rates: dict[str, float]) -> dict | None:
    """Table 5 per inference, summed over blocks, from measured rates (None for other models).

    rates: firing rate (spikes / elements, over all T) per LIF layer name, plus
    "<attn>.R_hat", the rate of K*V in each PSSA attention. DT: N = 3K tokens; PSSA and SDMB: N = K.
    The embedding and head are applied to K inputs (one per step: DT's three token embeddings
    read D_src = 1 + S + A values per step; its head reads the K state tokens), so their N is K.
    """
    if not isinstance(model, (DecisionTransformer, PSSA)):
        return None
    s = _symbols(model, context_length)
    D, N, K, T, r, layers = s["D"], s["N"], s["K"], s["T"], s["mlp_ratio"], s["layers"]
    rows = {"embedding": {"formula": "D_src D K", "mac": float(s["D_src"] * D * K), "sop": 0.0}}
    block_rates: dict[str, dict[str, float]] = {}
    if isinstance(model, DecisionTransformer):
        H = s["heads"]
        per_block = {"qkv": 3 * D * D * N, "f_qkv": (2 * D + 3 * H) * N * N, "attn_linear": D * D * N,
                     "mlp_linear1": r * D * D * N, "mlp_linear2": r * D * D * N}
        formulas = {"qkv": "3 D^2 N", "f_qkv": "(2D + 3H) N^2 (table 5: H = 1)", "attn_linear": "D^2 N",
                    "mlp_linear1": f"{r} D^2 N", "mlp_linear2": f"{r} D^2 N"}
        for row, ops in per_block.items():
            rows[row] = {"formula": f"{formulas[row]}, x {layers} blocks", "mac": float(layers * ops), "sop": 0.0}
    else:
        formulas = {"qkv": "T 3 D^2 N R_m", "f_qkv": "T D N^2 R_hat", "f_qkv_gating": "T D N (R_k + R_q)",
                    "attn_linear": "T D^2 N R_m", "mlp_linear1": f"T {r} D^2 N R_m", "mlp_linear2": f"T {r} D^2 N R_m"}
        sops = dict.fromkeys(formulas, 0.0)
        for i in range(layers):
            a, m = f"blocks.{i}.attn", f"blocks.{i}.mlp"
            R = {"qkv": rates[f"{a}.first_lif"], "hat": rates[f"{a}.R_hat"], "k": rates[f"{a}.k_lif"],
                 "q": rates[f"{a}.q_lif"], "attn_linear": rates[f"{a}.attn_lif"],
                 "mlp_linear1": rates[f"{m}.lif1"], "mlp_linear2": rates[f"{m}.lif2"]}
            block_rates[f"blocks.{i}"] = R
            sops["qkv"] += T * 3 * D * D * N * R["qkv"]
            sops["f_qkv"] += T * D * N * N * R["hat"]
            sops["f_qkv_gating"] += T * D * N * (R["k"] + R["q"])
            sops["attn_linear"] += T * D * D * N * R["attn_linear"]
            sops["mlp_linear1"] += T * r * D * D * N * R["mlp_linear1"]
            sops["mlp_linear2"] += T * r * D * D * N * R["mlp_linear2"]
        for row, value in sops.items():
            rows[row] = {"formula": f"{formulas[row]}, summed over {layers} blocks", "mac": 0.0, "sop": value}
    rows["prediction_head"] = {"formula": "D_tgt D K", "mac": float(s["D_tgt"] * D * K), "sop": 0.0}
    return {"model": "dt" if isinstance(model, DecisionTransformer) else "pssa", "symbols": s,
            "rates": block_rates, "rows": {row: rows[row] for row in ROWS if row in rows}}


def agreement(counted_rows: dict[str, dict[str, float]], analytic: dict | None) -> dict | None:
    """Counter vs table 5, row by row: relative differences of MACs and SOPs."""
    if analytic is None:
        return None
    out, worst = {}, 0.0
    for row in sorted(set(counted_rows) | set(analytic["rows"]), key=lambda r: ROWS.index(r) if r in ROWS else len(ROWS)):
        mine = counted_rows.get(row, {"mac": 0.0, "sop": 0.0})
        formula = analytic["rows"].get(row, {"mac": 0.0, "sop": 0.0})
        diff = max(_relative(mine[k], formula[k]) for k in ("mac", "sop"))
        worst = max(worst, diff)
        out[row] = {"counter": {k: mine[k] for k in ("mac", "sop")}, "analytic": {k: formula[k] for k in ("mac", "sop")},
                    "relative_difference": diff}
    return {"rows": out, "max_relative_difference": worst, "tolerance": AGREEMENT_TOLERANCE,
            "agree": worst <= AGREEMENT_TOLERANCE}


def _relative(a: float, b: float) -> float:
    scale = max(abs(a), abs(b))
    return 0.0 if scale == 0 else abs(a - b) / scale


# ----------------------------------------------------------------------------------------------
# The entry points


Context = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def _calls(contexts: Any) -> list[Context]:
    """A Batch-like, or a list of Batch-likes / (states, actions, returns_to_go, timesteps, mask)."""
    if hasattr(contexts, "states"):
        contexts = [contexts]
    calls = []
    for c in contexts:
        call = (c.states, c.actions, c.returns_to_go, c.timesteps, c.mask) if hasattr(c, "states") else tuple(c)
        if len(call) != 5:
            raise ValueError(f"a context is (states, actions, returns_to_go, timesteps, mask), got {len(call)} tensors")
        calls.append(call)
    if not calls:
        raise ValueError("no contexts to measure")
    lengths = {call[0].shape[1] for call in calls}
    if len(lengths) != 1:
        raise ValueError(f"contexts of different lengths {sorted(lengths)}: one inference must cover one context size")
    return calls


def measure_energy(model: PolicyModel, contexts: Any, e_mac_pj: float = E_MAC_PJ, e_ac_pj: float = E_AC_PJ) -> dict:
    """MACs, SOPs and energy (µJ) per inference step of `model.act` on real contexts.

    Runs `model.act` on every context (a batch of N windows = N inference steps) with the
    counter and the firing-rate recorder attached; every count is divided by the number of
    windows. Returns components (µJ, with "total"), counts ({component: {mac, sop}}),
    per_layer, analytic (table 5), agreement (counter vs table 5) and firing_rates
    (FiringRateRecorder's, as in metrics.json), plus what one inference covers.
    """
    calls = _calls(contexts)
    device = next(model.parameters()).device
    inferences = sum(call[0].shape[0] for call in calls)
    with torch.no_grad(), OperationCounter(model) as counter, FiringRateRecorder(model) as recorder:
        for call in calls:
            model.act(*(t.to(device) for t in call))

    per_layer, rows = {}, {}
    counts = {c: {"mac": 0.0, "sop": 0.0} for c in (*COMPONENTS, "total")}
    for name, op in counter.ops.items():
        component, row = classify(name, getattr(model, "energy_components", None))
        spiking = op.is_spiking(counter.model_spikes)
        mac, sop = (0.0, op.triggered / inferences) if spiking else (op.dense / inferences, 0.0)
        per_layer[name] = {
            "component": component, "row": row, "kind": op.kind, "input": "spikes" if spiking else "real",
            "dense": op.dense / inferences, "mac": mac, "sop": sop,
            "input_rate": op.nonzero / op.elements if spiking and op.elements else None,
            "energy_uj": _uj(mac, sop, e_mac_pj, e_ac_pj),
        }
        counts.setdefault(component, {"mac": 0.0, "sop": 0.0})  # "other": counted in the total
        for key, value in (("mac", mac), ("sop", sop)):
            counts[component][key] += value
            counts["total"][key] += value
            rows.setdefault(row, {"mac": 0.0, "sop": 0.0})[key] += value

    firing_rates = recorder.rates()
    rates = {name: r["rate"] for name, r in firing_rates.items()}
    for name, op in counter.ops.items():  # R-hat: the firing rate of K*V, which no LIF emits
        if op.kind == "positional":
            rates[name.removesuffix(".f(Q,K,V)") + ".R_hat"] = op.nonzero / op.elements
    context_length = calls[0][0].shape[1]
    analytic = analytic_counts(model, context_length, rates)
    return {
        "components": {c: _uj(v["mac"], v["sop"], e_mac_pj, e_ac_pj) for c, v in counts.items()},
        "counts": counts,
        "per_layer": per_layer,
        "analytic": analytic,
        "agreement": agreement(rows, analytic),
        "firing_rates": firing_rates,
        "not_counted": counter.ignored,
        "energy_pj": {"e_mac": e_mac_pj, "e_ac": e_ac_pj},
        "inference": {
            "per": "one action: one forward of one context window, every position computed",
            "inferences": inferences, "calls": len(calls), "context_length": context_length,
            "tokens": 3 * context_length if isinstance(model, DecisionTransformer) else context_length,
            "time_steps": getattr(getattr(model, "config", None), "time_steps", 1),
        },
        "units": {"components": "µJ per inference", "counts": "operations per inference"},
    }


def _uj(mac: float, sop: float, e_mac_pj: float, e_ac_pj: float) -> float:
    return (e_mac_pj * mac + e_ac_pj * sop) * 1e-6  # pJ -> µJ


@contextlib.contextmanager
def recording_act(model: PolicyModel, max_calls: int, seed: int = 0) -> Iterator[list[Context]]:
    """Record (on the CPU) up to `max_calls` inputs of `model.act`, uniformly over all its calls.

    Reservoir sampling: whatever the rollout's length, the kept calls are a uniform sample of
    its policy calls, so late (unpadded) windows are represented as well as early ones.
    `model.act` is an instance attribute while inside and the class's method again after.
    """
    kept: list[Context] = []
    rng = random.Random(seed)
    seen = 0
    act = model.act
    had_own = "act" in model.__dict__

    def act_and_record(*args):
        nonlocal seen
        slot = len(kept) if len(kept) < max_calls else rng.randrange(seen + 1)
        if slot < max_calls:
            context = tuple(t.detach().cpu().clone() for t in args)
            if slot == len(kept):
                kept.append(context)
            else:
                kept[slot] = context
        seen += 1
        return act(*args)

    model.act = act_and_record
    try:
        yield kept
    finally:
        if had_own:
            model.act = act
        else:
            del model.act


def collect_contexts(
    model: PolicyModel,
    task: Task,
    normalization: Normalization,
    target: float | None,
    episodes: int,
    seed: int,
    reference: tuple[float, float],
    device: torch.device | str = "cpu",
    max_steps: int = DEFAULTS.max_steps,
    max_episode_steps: int | None = None,
    run: str = "the policy",
) -> list[Context]:
    """The context windows `model.act` is given during an evaluation rollout (sdmb.running.evaluation).

    One rollout of `episodes` episodes at one target return; up to `max_steps` of its policy
    calls (each a batch of the live episodes' windows) are kept, sampled uniformly; episodes end
    at `max_episode_steps` when given (the profile's evaluation cap). Feed the
    result to `measure_energy`: firing rates are then those of evaluation, not assumed; `run` names
    the policy if its rollout turns non-finite.
    """
    with recording_act(model, max_steps, seed) as kept:
        rollout(model, task, normalization, [target], EvalSettings(episodes, seed, max_episode_steps=max_episode_steps), reference, device,
                run=run)
    return list(kept)

