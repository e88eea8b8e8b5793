"""results/claims.md and claims.csv: each claim of the paper, this harness's measurement of it, and a verdict.

The claims are the paper's (abstract, contributions, sec. 5, tables 1-4), quoted with where they stand;
everything else is computed from the committed runs: the profile's own (its tables) and every study
published beside them (results/studies/). Each SDMB reading present in a tree (docs/SDMB.md: what
R_t is, whether the neuron parameters are trained) is measured on its own, since no reading's number
stands for the paper's method.

One rule gives every verdict, the studies' (sdmb/reports/findings.py): two quantities differ only
where their 95% t-intervals over seeds do not overlap. A claim that SDMB is above (or below) X is
*supported* where SDMB's interval lies wholly on the claimed side of X's, *contradicted* where it lies
wholly on the other, *inconclusive at this scale* where they overlap (or a side has one seed), and
*not tested here* where no committed tree holds the runs it needs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from sdmb.core.io import write_text
from sdmb.data.tasks import get_task
from sdmb.models.variants import parse as parse_variant
from sdmb.reports.findings import Point, apart
from sdmb.reports.paper import ENERGY_TASK, display_name
from sdmb.reports.readings import ablation_of, reading_label, readings
from sdmb.reports.statistics import t_interval

SUPPORTED, CONTRADICTED, INCONCLUSIVE, NOT_TESTED = ("supported", "contradicted", "inconclusive at this scale",
                                                     "not tested here")
PROTOCOLS = ("last", "best")  # the harness's primary protocol, and DSFormer's (the paper's PSSA numbers)
READING_KEYS = ("reward_target", "train_neurons")  # the settings that make a reading (docs/SDMB.md); other sweeps do not


@dataclass(frozen=True)
class Source:
    """The runs of one committed tree, a row per run (sdmb/reports/sensitivity.py `study_frame`'s columns)."""

    name: str
    link: str  # from results/claims.md
    frame: pd.DataFrame
    models: dict[str, dict] | None = None  # method -> the model settings its runs had; None: the tree's own


@dataclass(frozen=True)
class Measurement:
    source: str
    link: str
    reading: str
    protocol: str
    tasks: tuple[str, ...]
    seeds: int
    ours: Point  # SDMB's
    other: Point  # what the claim compares it with
    verdict: str


@dataclass(frozen=True)
class Claim:
    key: str
    text: str  # the paper's words
    evidence: str  # where in the paper, and its numbers
    other: str  # what SDMB is compared with: a method, or a quantity's name
    higher: bool  # the claim says SDMB's quantity is the higher one
    quantity: str  # what is compared, per seed
    settle: str  # what would settle it beyond this harness's scale


CLAIMS = (
    Claim("mujoco-vs-pssa", "SDMB has the highest MuJoCo average, above PSSA (the DSFormer backbone)",
          "Table 1, MuJoCo mean: SDMB 75.4, PSSA 73.8", "pssa", True, "score",
          "all nine MuJoCo tasks at the paper's scale (the paper profile on a cluster)"),
    Claim("mujoco-vs-dt", "SDMB has the highest MuJoCo average, above DT", "Table 1, MuJoCo mean: SDMB 75.4, DT 74.7",
          "dt", True, "score", "all nine MuJoCo tasks at the paper's scale (the paper profile on a cluster)"),
    Claim("adroit-vs-pssa", "SDMB has the highest Adroit average, above PSSA", "Table 2, Adroit mean: SDMB 55.9, PSSA 48.6",
          "pssa", True, "adroit", "the paper profile's Adroit tasks (Minari's D4RL/<env>/*-v2, network needed)"),
    Claim("entropy", "The maximum-entropy term raises the score (SDMB above SDMB without it)",
          "Table 3 (Adroit door): average 48.6 against 42.7", "noentropy", True, "score",
          "the ablation on the paper's door tasks at its scale, with more seeds than one (the paper used seed 2025)"),
    Claim("energy", "SDMB uses 49.7% less energy per inference than PSSA", "Table 4 (hopper-medium-replay): 48.3 against 96.1 µJ",
          "pssa", False, "energy", "the paper-scale models (embed 256, 3 blocks, K 20) on hopper-medium-replay"),
    Claim("robustness", "SDMB performs exceptionally under noise: its score falls less than PSSA's on noisy data",
          "Contributions (3); sec. 1: 'significantly improves the policy generalization performance in the presence of noise'",
          "pssa", False, "noise_drop", "the noise study at the paper's scale, on more tasks than hopper-medium"),
    Claim("stability", "SDMB enhances the stability of training: its final policy stays near its best (a smaller best - last gap than PSSA's)",
          "Sec. 1: 'This mechanism not only enhances the stability of training'; no table", "pssa", False, "gap",
          "training curves at the paper's scale (100k steps), where a collapse would show over more evaluation points"),
)


# ------------------------------------------------------------------------------------ readings
def _model(method: str, defaults: dict[str, dict]) -> dict:
    if method in defaults:  # recorded as run (a published study's source.json)
        return defaults[method]
    variant = parse_variant(method)
    return {**defaults.get(variant.base, {}), **dict(variant.changes)}


def _readings(frame: pd.DataFrame, defaults: dict[str, dict]) -> dict[str, str]:
    """SDMB method -> its reading: each named reading, and its variants that change only the reading's settings."""
    return {m: reading_label(_model(m, defaults)) for m in readings(frame["method"].unique())
            if all(k in READING_KEYS for k, _ in parse_variant(m).changes)}


# ------------------------------------------------------------------------------------- measuring
def _per_seed(frame: pd.DataFrame, method: str, value: Callable[[pd.DataFrame], pd.Series], tasks) -> pd.Series:
    rows = frame[(frame["method"] == method) & frame["task"].isin(tasks)]
    return value(rows).groupby(rows["seed"]).mean()


def _clean(frame: pd.DataFrame) -> pd.DataFrame:
    """The runs on clean data, evaluated without noise."""
    return frame[(frame["data_noise"].fillna("") == "") & (frame["eval_obs_noise"].fillna(0) == 0)]


def _common_tasks(frame: pd.DataFrame, methods: Sequence[str], keep: Callable[[str], bool]) -> tuple[str, ...]:
    clean = _clean(frame)
    sets = [set(clean.loc[clean["method"] == m, "task"]) for m in methods]
    return tuple(sorted(t for t in set.intersection(*sets) if keep(t))) if sets and all(sets) else ()


def _noise_drop(frame: pd.DataFrame, method: str, protocol: str) -> pd.Series:
    """Per seed, the mean over noisy tasks of (clean score - noisy score) of the same seed."""
    rows = frame[frame["method"] == method]
    clean = _clean(rows)
    noisy = rows.drop(clean.index)
    base = clean.set_index(["parent_task", "seed"])[f"score_{protocol}"]
    drops = [base.get((r.parent_task, r.seed), math.nan) - getattr(r, f"score_{protocol}") for r in noisy.itertuples()]
    return pd.Series(drops, index=noisy["seed"].to_numpy(), dtype=float).groupby(level=0).mean().dropna()


def _verdict(ours: Point, other: Point, higher: bool) -> str:
    """The studies' rule: only intervals apart decide, and then the side SDMB's lies on."""
    if not apart(ours, other):
        return INCONCLUSIVE
    return SUPPORTED if (ours.mean > other.mean) == higher else CONTRADICTED


def measure(claim: Claim, source: Source, sdmb: str, reading: str) -> list[Measurement]:
    """The claim measured on one source for one SDMB reading, per protocol (energy: once)."""
    frame, other = source.frame, (ablation_of(sdmb) if claim.other == "noentropy" else claim.other)
    if other is None or other not in set(frame["method"]):
        return []
    protocols = ("-",) if claim.quantity in ("energy", "gap") else PROTOCOLS  # a gap is of both protocols at once
    suite = "adroit" if claim.quantity == "adroit" else "mujoco"
    out = []
    for protocol in protocols:
        if claim.quantity == "noise_drop":
            series = [_noise_drop(frame, m, protocol) for m in (sdmb, other)]
            tasks = tuple(sorted(set(frame.loc[frame["method"] == sdmb, "task"])))
        else:
            keep = (lambda t: t == ENERGY_TASK) if claim.quantity == "energy" else (lambda t: get_task(t).suite == suite)
            tasks = _common_tasks(frame, (sdmb, other), keep)
            column = {"energy": lambda rows: rows["energy_uj"],
                      "gap": lambda rows: rows["score_best"] - rows["score_last"]}.get(
                claim.quantity, lambda rows, p=protocol: rows[f"score_{p}"])
            series = [_per_seed(frame, m, column, tasks) for m in (sdmb, other)] if tasks else []
        if not series or any(s.dropna().empty for s in series):
            continue
        ours, theirs = (Point(name, *t_interval(s.dropna())) for name, s in zip((sdmb, other), series))
        out.append(Measurement(source.name, source.link, reading, protocol, tasks, int(series[0].dropna().size),
                               ours, theirs, _verdict(ours, theirs, claim.higher)))
    return out


def ledger(sources: Sequence[Source], defaults: dict[str, dict]) -> dict[str, list[Measurement]]:
    """Claim key -> its measurements, each SDMB reading apart, each on the first source that measures it
    (the profile's own runs first, then the studies in order). A study's reading is read from the model
    settings its own runs had where it recorded them (a study made on quick's `sdmb` is quick's reading), else
    from `defaults`, the tree's."""
    by_source = [(source, _readings(source.frame, source.models or defaults))
                 for source in sources if not source.frame.empty]  # a tree with no finished run yet measures nothing
    found: dict[str, list[Measurement]] = {c.key: [] for c in CLAIMS}
    for claim in CLAIMS:
        done: set[str] = set()
        for source, methods in by_source:
            for sdmb, reading in methods.items():
                if reading not in done and (measured := measure(claim, source, sdmb, reading)):
                    found[claim.key] += measured
                    done.add(reading)
    return found


# ------------------------------------------------------------------------------------- writing
def _overall(measurements: list[Measurement]) -> str:
    """The claim's verdict: one word where every measurement agrees, else each reading's (per protocol)."""
    if not measurements:
        return NOT_TESTED
    if len({m.verdict for m in measurements}) == 1:
        return measurements[0].verdict
    by_reading: dict[str, list[Measurement]] = {}
    for m in measurements:
        by_reading.setdefault(m.reading, []).append(m)
    return "; ".join(f"{reading}: " + ", ".join(f"{m.verdict}" + ("" if m.protocol == "-" else f" (`{m.protocol}`)") for m in ms)
                     for reading, ms in by_reading.items())


def _cell(m: Measurement, digits: int, relative: bool) -> str:
    protocol = "" if m.protocol == "-" else f", `{m.protocol}`"
    change = f" ({100 * (m.ours.mean / m.other.mean - 1):+.1f}%)" if relative and m.other.mean else ""
    return (f"{m.reading}: {m.ours.text(digits)} against {display_name(m.other.label)} {m.other.text(digits)}{change} "
            f"([{m.source}]({m.link}), {', '.join(m.tasks)}, {m.seeds} seeds{protocol}) → **{m.verdict}**")


def claims_frame(found: dict[str, list[Measurement]]) -> pd.DataFrame:
    rows = [{"claim": key, "source": m.source, "reading": m.reading, "protocol": m.protocol, "tasks": " ".join(m.tasks),
             "seeds": m.seeds, "sdmb_method": m.ours.label, "sdmb_mean": m.ours.mean, "sdmb_low": m.ours.low,
             "sdmb_high": m.ours.high, "other": m.other.label, "other_mean": m.other.mean, "other_low": m.other.low,
             "other_high": m.other.high, "verdict": m.verdict} for key, ms in found.items() for m in ms]
    return pd.DataFrame(rows, columns=["claim", "source", "reading", "protocol", "tasks", "seeds", "sdmb_method", "sdmb_mean",
                                       "sdmb_low", "sdmb_high", "other", "other_mean", "other_low", "other_high", "verdict"])


def render_claims(found: dict[str, list[Measurement]], profile: str) -> str:
    lines = [
        "# The paper's claims, measured", "",
        f"Generated by `sdmb tables` (profile `{profile}`) from the committed runs: this profile's ([tables.md](tables.md)) "
        "and every study published beside them. Every number is a mean over seeds with its 95% t-interval; "
        "one rule gives each verdict: SDMB's interval wholly on the claimed side of the other's is *supported*, "
        "wholly on the other side *contradicted*, overlapping *inconclusive at this scale*; *not tested here* where "
        "no committed tree has the runs. Each SDMB reading of the paper (docs/SDMB.md) is measured apart: no "
        "reading's number is the paper's method. Per-measurement rows: [claims.csv](claims.csv).", "",
        "| claim | the paper's evidence | measured here | verdict | what would settle it |",
        "|---|---|---|---|---|",
    ]
    for claim in CLAIMS:
        found_here = found[claim.key]
        energy = claim.quantity == "energy"
        measured = "<br>".join(_cell(m, 3 if energy else 1, energy) for m in found_here) or "no committed run measures it"
        lines.append(f"| {claim.text} | {claim.evidence} | {measured} | {_overall(found_here)} | {claim.settle} |")
    return "\n".join(lines) + "\n"


def write_claims(sources: Sequence[Source], defaults: dict[str, dict], profile: str, md: Path, csv: Path) -> list[Path]:
    found = ledger(sources, defaults)
    write_text(md, render_claims(found, profile))
    write_text(csv, claims_frame(found).to_csv(index=False, float_format="%.6g"))
    return [md, csv]
