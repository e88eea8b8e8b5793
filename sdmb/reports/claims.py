"""results/claims.md and claims.csv: each claim of the paper, this harness's measurement of it, and a verdict.

The claims are the paper's (abstract, contributions, sec. 5, tables 1-4), quoted with where they stand;
everything else is computed from the committed runs: the profile's own (its tables) and every study
published beside them (results/studies/). Each SDMB reading present in a tree (docs/SDMB.md: what
R_t is, whether the neuron parameters are trained) is measured on its own, since no reading's number
stands for the paper's method.

Every verdict comes from the paired effect, SDMB minus the other on the same (task, seed), with its
task-stratified 95% interval and sign-flip p-value (sdmb/reports/effects.py), the p-values Holm-corrected
over the whole ledger (every claim x reading x protocol is one test of one family):

- *supported*: corrected p < 0.05 with the effect on the claimed side;
- *contradicted*: corrected p < 0.05 with the effect on the other side;
- *contradicted as stated*: no decided side, but the interval stops short of the paper's claimed effect
  (+5.9 points, -49.7% energy): the claim's size is ruled out although its sign is not;
- *inconclusive at this scale*: neither; *not tested here*: no committed tree holds the runs.

A comparison against a baseline names the baseline's level as a % of its published score on the same
tasks (the paper's table 1 / 2 columns: its PSSA, and DT's, which are the DT paper's own numbers); a
line whose baseline stands below 90% of it says so.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import pandas as pd

from sdmb.core.io import write_text
from sdmb.data.tasks import get_task
from sdmb.models.variants import parse as parse_variant
from sdmb.reports.effects import ALPHA, Effect, holm, paired_effect
from sdmb.reports.paper import ENERGY_TASK, Reported, display_name
from sdmb.reports.readings import ablation_of, reading_label, readings

SUPPORTED, CONTRADICTED, AS_STATED, INCONCLUSIVE, NOT_TESTED = (
    "supported", "contradicted", "contradicted as stated", "inconclusive at this scale", "not tested here")
PROTOCOLS = ("last", "best")  # the harness's primary protocol, and DSFormer's (the paper's PSSA numbers)
READING_KEYS = ("reward_target", "train_neurons")  # the settings that make a reading (docs/SDMB.md); other sweeps do not
BASELINE_FLOOR = 90.0  # % of its published score below which a baseline is named as under its level
REPORTED_CSV = Path("paper/reported.csv")
PUBLISHED_TABLE = {"mujoco": 1, "adroit": 2}  # where the paper prints each suite's baseline columns


@dataclass(frozen=True)
class Source:
    """The runs of one committed tree, a row per run (sdmb/reports/sensitivity.py `study_frame`'s columns)."""

    name: str
    link: str  # from results/claims.md
    frame: pd.DataFrame
    models: dict[str, dict] | None = None  # method -> the model settings its runs had; None: the tree's own


@dataclass(frozen=True)
class Claim:
    key: str
    text: str  # the paper's words
    evidence: str  # where in the paper, and its numbers
    other: str  # what SDMB is compared with: a method, or "noentropy" (the reading's own ablation)
    quantity: str  # what is compared, per (task, seed)
    claimed: float | None  # the paper's effect, SDMB minus the other (points; % for energy); None: no size given
    settle: str  # what would settle it beyond this harness's scale
    higher: bool = True  # the claim says SDMB's quantity is the higher one (a claimed effect gives its sign)

    @property
    def relative(self) -> bool:
        return self.quantity == "energy"

    @property
    def unit(self) -> str:
        return "%" if self.relative else " points" if self.quantity in ("score", "adroit", "noise_drop", "gap") else ""


CLAIMS = (
    Claim("mujoco-vs-pssa", "SDMB has the highest MuJoCo average, above PSSA (the DSFormer backbone)",
          "Table 1, MuJoCo mean: SDMB 75.4, PSSA 73.8", "pssa", "score", 75.4 - 73.8,
          "all nine MuJoCo tasks at the paper's scale (the paper profile on a cluster)"),
    Claim("mujoco-vs-dt", "SDMB has the highest MuJoCo average, above DT", "Table 1, MuJoCo mean: SDMB 75.4, DT 74.7",
          "dt", "score", 75.4 - 74.7, "all nine MuJoCo tasks at the paper's scale (the paper profile on a cluster)"),
    Claim("adroit-vs-pssa", "SDMB has the highest Adroit average, above PSSA", "Table 2, Adroit mean: SDMB 55.9, PSSA 48.6",
          "pssa", "adroit", 55.9 - 48.6, "the paper profile's Adroit tasks (Minari's D4RL/<env>/*-v2, network needed)"),
    Claim("entropy", "The maximum-entropy term raises the score (SDMB above SDMB without it)",
          "Table 3 (Adroit door): average 48.6 against 42.7", "noentropy", "score", 48.6 - 42.7,
          "the ablation on the paper's door tasks at its scale, with more seeds than one (the paper used seed 2025)"),
    Claim("energy", "SDMB uses 49.7% less energy per inference than PSSA", "Table 4 (hopper-medium-replay): 48.3 against 96.1 µJ",
          "pssa", "energy", 100 * (48.3 / 96.1 - 1),
          "the paper-scale models (embed 256, 3 blocks, K 20) on hopper-medium-replay", higher=False),
    Claim("robustness", "SDMB performs exceptionally under noise: its score falls less than PSSA's on noisy data",
          "Contributions (3); sec. 1: 'significantly improves the policy generalization performance in the presence of noise'",
          "pssa", "noise_drop", None, "the noise study at the paper's scale, on more tasks than hopper-medium", higher=False),
    Claim("stability", "SDMB enhances the stability of training: its final policy stays near its best (a smaller best - last gap than PSSA's)",
          "Sec. 1: 'This mechanism not only enhances the stability of training'; no table", "pssa", "gap", None,
          "training curves at the paper's scale (100k steps), where a collapse would show over more evaluation points",
          higher=False),
)


@dataclass(frozen=True)
class Measurement:
    source: str
    link: str
    reading: str
    protocol: str  # "last", "best", or "-" for a quantity of both (gap) or of neither (energy)
    tasks: tuple[str, ...]
    ours: str  # SDMB's method name in the tree
    other: str
    effect: Effect
    claimed: float | None
    higher: bool
    unit: str
    baseline_level: float | None  # the other's mean as a % of its published mean on the same tasks
    p_adjusted: float = math.nan
    verdict: str = INCONCLUSIVE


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
def _clean(frame: pd.DataFrame) -> pd.DataFrame:
    """The runs on clean data, evaluated without noise."""
    return frame[(frame["data_noise"].fillna("") == "") & (frame["eval_obs_noise"].fillna(0) == 0)]


def _noise_drops(frame: pd.DataFrame, method: str, protocol: str) -> pd.Series:
    """(noisy case, seed) -> the clean score of the same parent task and seed minus the noisy score."""
    rows = frame[frame["method"] == method]
    clean = _clean(rows)
    base = clean.set_index(["parent_task", "seed"])[f"score_{protocol}"]
    noisy = rows.drop(clean.index)
    case = [f"{r.task} (evaluation noise {r.eval_obs_noise:g})" if (r.eval_obs_noise or 0) > 0 else r.task
            for r in noisy.itertuples()]
    drops = [base.get((r.parent_task, r.seed), math.nan) - getattr(r, f"score_{protocol}") for r in noisy.itertuples()]
    return pd.Series(drops, index=pd.MultiIndex.from_arrays([case, noisy["seed"].to_numpy()]), dtype=float).dropna()


def _values(frame: pd.DataFrame, method: str, claim: Claim, protocol: str) -> pd.Series:
    """(task, seed) -> the claim's quantity for one method's runs."""
    if claim.quantity == "noise_drop":
        return _noise_drops(frame, method, protocol)
    rows = _clean(frame)
    rows = rows[rows["method"] == method]
    if claim.quantity == "energy":
        rows, column = rows[rows["task"] == ENERGY_TASK], rows["energy_uj"]
    elif claim.quantity == "gap":
        column = rows["score_best"] - rows["score_last"]
    else:
        suite = "adroit" if claim.quantity == "adroit" else "mujoco"
        rows = rows[[get_task(t).suite == suite for t in rows["task"]]]
        column = rows[f"score_{protocol}"]
    column = column.loc[rows.index]
    return pd.Series(column.to_numpy(float), index=pd.MultiIndex.from_frame(rows[["task", "seed"]])).dropna()


def _pairs(ours: pd.Series, theirs: pd.Series) -> dict[str, tuple[list[float], list[float]]]:
    """task -> (SDMB's values, the other's) over the seeds both ran, in seed order."""
    common = sorted(set(ours.index) & set(theirs.index))
    out: dict[str, tuple[list[float], list[float]]] = {}
    for task, seed in common:
        a, b = out.setdefault(task, ([], []))
        a.append(float(ours[(task, seed)]))
        b.append(float(theirs[(task, seed)]))
    return dict(sorted(out.items()))


def _published_level(frame: pd.DataFrame, other: str, tasks: Sequence[str], protocol: str,
                     reported: Reported | None) -> float | None:
    """The other method's mean over `tasks` as a % of the paper's column for it (None where it prints none)."""
    if reported is None or other not in ("pssa", "dt", "bc"):
        return None
    published = []
    for task in tasks:
        value = reported.get(PUBLISHED_TABLE.get(get_task(task).suite, 0), task, other)
        if value is None or value.mean is None:
            return None
        published.append(value.mean)
    rows = _clean(frame)
    ours = rows[(rows["method"] == other) & rows["task"].isin(tasks)].groupby("task")[f"score_{protocol}"].mean()
    if len(ours) < len(tasks) or not sum(published):
        return None
    return float(100 * ours.mean() / (sum(published) / len(published)))


def measure(claim: Claim, source: Source, sdmb: str, reading: str, reported: Reported | None = None) -> list[Measurement]:
    """The claim measured on one source for one SDMB reading, per protocol (energy and gap: once)."""
    frame, other = source.frame, (ablation_of(sdmb) if claim.other == "noentropy" else claim.other)
    if other is None or other not in set(frame["method"]):
        return []
    protocols = ("-",) if claim.quantity in ("energy", "gap") else PROTOCOLS  # a gap is of both protocols at once
    out = []
    for protocol in protocols:
        pairs = _pairs(_values(frame, sdmb, claim, protocol), _values(frame, other, claim, protocol))
        effect = paired_effect(pairs, relative=claim.relative)
        if effect is None:
            continue
        level = (_published_level(frame, other, tuple(pairs), protocol, reported)
                 if claim.quantity in ("score", "adroit") else None)
        out.append(Measurement(source.name, source.link, reading, protocol, tuple(pairs), sdmb, other, effect,
                               claim.claimed, claim.higher, claim.unit, level))
    return out


def _verdict(m: Measurement) -> str:
    effect = m.effect
    decided = m.p_adjusted < ALPHA and effect.point != 0 and math.isfinite(effect.low)
    if decided:
        return SUPPORTED if (effect.point > 0) == m.higher else CONTRADICTED
    if m.claimed is not None and math.isfinite(effect.low):  # the claimed size beyond the interval, towards no effect
        short_of_it = effect.high < m.claimed if m.claimed > 0 else effect.low > m.claimed
        if short_of_it:
            return AS_STATED
    return INCONCLUSIVE


def _reported() -> Reported | None:
    return Reported.from_csv(REPORTED_CSV) if REPORTED_CSV.exists() else None


def ledger(sources: Sequence[Source], defaults: dict[str, dict], reported: Reported | None = None) -> dict[str, list[Measurement]]:
    """Claim key -> its measurements, each SDMB reading apart, each on the first source that measures it
    (the profile's own runs first, then the studies in order), with Holm-corrected p-values and verdicts.

    A study's reading is read from the model settings its own runs had where it recorded them (a study made
    on quick's `sdmb` is quick's reading), else from `defaults`, the tree's."""
    reported = reported if reported is not None else _reported()
    by_source = [(source, _readings(source.frame, source.models or defaults))
                 for source in sources if not source.frame.empty]  # a tree with no finished run yet measures nothing
    found: dict[str, list[Measurement]] = {c.key: [] for c in CLAIMS}
    for claim in CLAIMS:
        done: set[str] = set()
        for source, methods in by_source:
            for sdmb, reading in methods.items():
                if reading not in done and (measured := measure(claim, source, sdmb, reading, reported)):
                    found[claim.key] += measured
                    done.add(reading)
    family = [m for ms in found.values() for m in ms]
    adjusted = iter(holm([m.effect.p for m in family]))
    for key, ms in found.items():
        found[key] = [replace(m, p_adjusted=next(adjusted)) for m in ms]
        found[key] = [replace(m, verdict=_verdict(m)) for m in found[key]]
    return found


# ------------------------------------------------------------------------------------- writing
def _overall(measurements: list[Measurement]) -> str:
    """The claim's verdict: one word where every measurement agrees, else how many lines say each."""
    if not measurements:
        return NOT_TESTED
    verdicts = [m.verdict for m in measurements]
    if len(set(verdicts)) == 1:
        return verdicts[0]
    return ", ".join(f"{v} ({verdicts.count(v)} of {len(verdicts)})" for v in dict.fromkeys(verdicts))


def _number(value: float, unit: str, digits: int) -> str:
    return f"{value:+.{digits}f}{unit}"


def _p(value: float) -> str:
    return "< 0.001" if value < 0.001 else f"= {value:.3f}"


def _power(m: Measurement) -> str:
    observed, claimed = m.effect.seeds_for_power(m.effect.point), m.effect.seeds_for_power(m.claimed)
    text = f"{observed} at the observed effect" if observed else "none at a zero effect"
    if m.claimed is not None:
        text += f", {claimed} at the claimed {_number(m.claimed, m.unit, 1)}" if claimed else ""
    return text


def _level(m: Measurement) -> str:
    if m.baseline_level is None:
        return ""
    name = display_name(m.other)
    if m.baseline_level < BASELINE_FLOOR:
        return f" · ⚠ {name} at {m.baseline_level:.0f}% of its published score: a baseline below its published level"
    return f" · {name} at {m.baseline_level:.0f}% of its published score"


def render_line(m: Measurement, short: dict[str, str]) -> str:
    e, digits = m.effect, (1 if m.unit else 3)
    interval = f"[{e.low:.{digits}f}, {e.high:.{digits}f}]" if math.isfinite(e.low) else "(no interval: one seed)"
    protocol = "" if m.protocol == "-" else f" · `{m.protocol}`"
    return (f"- **{m.verdict}** · {display_name(m.ours)} − {display_name(m.other)} = "
            f"{_number(e.point, m.unit, digits)} {interval}, p {_p(e.p)} (Holm: p {_p(m.p_adjusted)}), "
            f"n = {e.tasks} tasks × {e.seeds_per_task} seeds{protocol} · {m.reading} · {short[m.source]}"
            f" · seeds per task for 80% power: {_power(m)}{_level(m)}")


def claims_frame(found: dict[str, list[Measurement]]) -> pd.DataFrame:
    rows = [{"claim": key, "source": m.source, "reading": m.reading, "protocol": m.protocol, "tasks": " ".join(m.tasks),
             "n_tasks": m.effect.tasks, "seeds_per_task": m.effect.seeds_per_task, "pairs": m.effect.pairs,
             "sdmb_method": m.ours, "other": m.other, "relative": m.effect.relative, "effect": m.effect.point,
             "effect_low": m.effect.low, "effect_high": m.effect.high, "p": m.effect.p, "p_holm": m.p_adjusted,
             "claimed_effect": m.claimed, "within_task_sd": m.effect.within_sd,
             "seeds_80pct_observed": m.effect.seeds_for_power(m.effect.point),
             "seeds_80pct_claimed": m.effect.seeds_for_power(m.claimed), "baseline_level_pct": m.baseline_level,
             "verdict": m.verdict} for key, ms in found.items() for m in ms]
    columns = ["claim", "source", "reading", "protocol", "tasks", "n_tasks", "seeds_per_task", "pairs", "sdmb_method",
               "other", "relative", "effect", "effect_low", "effect_high", "p", "p_holm", "claimed_effect",
               "within_task_sd", "seeds_80pct_observed", "seeds_80pct_claimed", "baseline_level_pct", "verdict"]
    return pd.DataFrame(rows, columns=columns)


def render_claims(found: dict[str, list[Measurement]], profile: str, ladder: str | None = None) -> str:
    """The ledger; `ladder`: the budget ladder's report, named where a baseline's level is in question."""
    measured = [m for ms in found.values() for m in ms]
    names = list(dict.fromkeys(m.source for m in measured))  # the trees some line comes from, in the ledger's order
    short = {name: f"[{i + 1}]" for i, name in enumerate(names)}
    links = {m.source: m.link for m in measured}
    lines = [
        "# The paper's claims, measured", "",
        f"Generated by `sdmb tables` (profile `{profile}`) from the committed runs. Each line: the verdict; the "
        "effect, SDMB minus the other on the same (task, seed), with its task-stratified 95% bootstrap interval "
        "(small-sample corrected) and its sign-flip permutation p, Holm-corrected over the "
        f"{len(measured)} lines of this ledger; n; the protocol; the reading of the paper (docs/SDMB.md); the tree; "
        "the seeds per task that would give 80% power; and, against a baseline, its level as a % of its published "
        "score on the same tasks (the paper's table 1 / 2 columns; DT's are the DT paper's own numbers). "
        "*Supported* / *contradicted*: the corrected p < 0.05, the effect on the claimed / the other side; "
        "*contradicted as stated*: the interval stops short of the claimed effect; otherwise *inconclusive at this scale*. "
        "Rules: sdmb/reports/claims.py; per-line numbers: [claims.csv](claims.csv).", "",
        "Trees: " + ("; ".join(f"{short[n]} [{n}]({links[n]})" for n in names) or "none") + ".", "",
    ]
    if ladder and any(m.baseline_level is not None and m.baseline_level < BASELINE_FLOOR for m in measured):
        lines += [f"A ⚠ names a baseline below its published level at its tree's budget: the [budget ladder]({ladder}) "
                  "measures each baseline's score against its training steps and schedule.", ""]
    for claim in CLAIMS:
        ms = found[claim.key]
        size = f"; claimed effect {_number(claim.claimed, claim.unit, 1)}" if claim.claimed is not None else ""
        lines += [f"## {claim.text}: {_overall(ms)}", "", f"The paper: {claim.evidence}{size}. "
                  f"What would settle it: {claim.settle}.", ""]
        lines += [render_line(m, short) for m in ms] or ["- no committed run measures it"]
        lines.append("")
    return "\n".join(lines)


def write_claims(sources: Sequence[Source], defaults: dict[str, dict], profile: str, md: Path, csv: Path,
                 ladder: str | None = None) -> list[Path]:
    found = ledger(sources, defaults)
    write_text(md, render_claims(found, profile, ladder))
    write_text(csv, claims_frame(found).to_csv(index=False, float_format="%.6g"))
    return [md, csv]
