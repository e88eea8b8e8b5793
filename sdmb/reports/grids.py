"""The paper's table layouts as grids of formatted cells, which markdown.py and appendix.py render.

Tables 1-3 put tasks in rows and methods in columns, each method's reproduced score paired with
the paper's; table 4 puts components in rows; the hyperparameters put settings in rows. A cell
with nothing to show is empty, and one footnote per table says why, grouped by reason.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from sdmb.data.d4rl import versions_note
from sdmb.reports.collect import LAST_K, PROTOCOL_LABELS
from sdmb.reports.paper import ENERGY_COMPONENTS, ENERGY_TASK, PAPER_ENERGY_REDUCTION_PCT, display_name
from sdmb.reports.tables import MEAN_ROW, MISSING_ENERGY, MISSING_RUN, EnergyTable, ScoreRow, ScoreTable

PARTIAL = "†"  # marks a cell averaged over fewer seeds than planned
OVERRIDE = "*"  # marks a hyperparameter the profile sets

PROTOCOL_TEXT = {
    "last": "the final evaluation at the primary (first) return-to-go target: what the trained policy scores.",
    "best": "the maximum over every evaluation point and every target: DSFormer's published protocol, "
            "which the paper's PSSA numbers follow (optimistic: it selects on the evaluation itself).",
    "last3": f"the mean over the last {LAST_K} evaluation points at the primary target: a smoothed `last`, "
             "less noisy than it (this harness's; CORL reports the final and the best score).",
}


# ----------------------------------------------------------------------------------- formatting
def fmt(value: float | None, signed: bool = False) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    return f"{value:+.1f}" if signed else f"{value:.1f}"


def _has_spread(summary) -> bool:
    """Whether a summary's std says anything: one seed (n = 1) has none, so its cell shows the value alone."""
    return summary.n > 1 and not math.isnan(summary.std)


def fmt_summary(summary) -> str:
    if summary is None:
        return "—"
    if not _has_spread(summary):
        return fmt(summary.mean)
    return f"{summary.mean:.1f} ± {summary.std:.1f}"


def fmt_energy(summary) -> str:
    """Like fmt_summary, but 3 significant digits below 10 µJ: CPU-sized models cost far less than the paper's."""
    if summary is None or abs(summary.mean) >= 10 or summary.mean == 0:
        return fmt_summary(summary)
    std = f" ± {summary.std:.2g}" if _has_spread(summary) else ""
    return f"{summary.mean:.3g}{std}"


SAVING_LABEL = "SDMB total vs PSSA's"  # the row (column group) of each SDMB reading's total energy against PSSA's


def saving_words(percent: float) -> str:
    """'below' or 'above' PSSA's total, from the sign of a saving 100 (1 − total / PSSA's): a reader never
    has to undo a negative saving ("below ... -29.0")."""
    return "below" if percent >= 0 else "above"


def fmt_saving(summary) -> str:
    """A saving vs PSSA as its size and direction: '49.7% below', '27.7 ± 3.7% above' (the number is |saving|)."""
    if summary is None:
        return "—"
    size = f"{abs(summary.mean):.1f}" + (f" ± {summary.std:.1f}" if _has_spread(summary) else "")
    return f"{size}% {saving_words(summary.mean)}"


def spread_text(counts: Sequence[int]) -> str:
    """What a cell's number is, given the seed counts of the cells: 'mean ± std over seeds' and, where a cell
    has one seed, that it shows that seed's value alone (no spread to give)."""
    counts = sorted(set(counts))
    if counts == [1]:
        return "one seed per cell (n = 1: its value alone, no spread)"
    seeds = f" ({'/'.join(map(str, counts))} seeds per cell)" if counts else ""
    single = "; a cell of one seed shows its value alone" if 1 in counts else ""
    return f"mean ± std over seeds{seeds}{single}"


def fmt_paper(value, note: str = "") -> str:
    if value is None or value.mean is None:
        return note or "not in the paper"
    return fmt(value.mean) if value.std is None else f"{value.mean:.1f} ± {value.std:.1f}"


def _value(summary) -> str:
    return "" if summary is None else fmt_summary(summary)


def _paper(value) -> str:
    return "" if value is None or value.mean is None else fmt_paper(value)


# ----------------------------------------------------------------------------------- the grid
@dataclass(frozen=True)
class Cell:
    text: str = ""
    bold: bool = False
    mark: str = ""  # a footnote marker after the text
    span: int = 1  # columns this cell covers (a value shared by every method)


@dataclass(frozen=True)
class Column:
    label: str  # the column's own header ("ours", "paper", or a method's name)
    group: str = ""  # a header over paired columns ("BC"); "" for a column on its own
    align: str = "r"  # "l" or "r"


@dataclass(frozen=True)
class Section:
    """A full-width row that opens a group of rows (a task of table 4, a block of settings)."""

    text: str


@dataclass
class Grid:
    number: str  # "1a", "4", ...: the table's number in the appendix
    title: str
    caption: str
    columns: list[Column]
    rows: list[list[Cell] | Section]
    rules: set[int] = field(default_factory=set)  # indices of rows preceded by a rule
    footnotes: list[str] = field(default_factory=list)
    key: str = ""  # a label for cross-references

    @property
    def name(self) -> str:
        """The title without its 'Table N: ' prefix, for a heading that numbers the table itself."""
        prefix, colon, rest = self.title.partition(": ")
        return rest if colon and prefix.startswith("Table ") else self.title

    @property
    def groups(self) -> list[tuple[str, int]]:
        """The header's upper row: (group, span) over consecutive columns."""
        out: list[tuple[str, int]] = []
        for column in self.columns:
            if out and column.group and out[-1][0] == column.group:
                out[-1] = (column.group, out[-1][1] + 1)
            else:
                out.append((column.group, 1))
        return out


class _Empty:
    """Collects why cells are empty, so that one footnote says it for all of them."""

    def __init__(self):
        self.cells: dict[str, list[tuple[str, str]]] = {}  # reason -> [(row, column)]

    def add(self, reason: str, row: str, column: str) -> None:
        self.cells.setdefault(reason, []).append((row, column))

    def footnote(self, rows: list[str], columns: list[str]) -> str:
        """'Empty cells: reason: where. ...'; a whole column or a whole row is named as such."""
        parts = []
        for reason, cells in self.cells.items():
            where, left = [], list(dict.fromkeys(cells))
            for column in dict.fromkeys(c for _, c in left):
                if {r for r, c in left if c == column} >= set(rows):
                    where.append(f"column {column}")
                    left = [(r, c) for r, c in left if c != column]
            for row in dict.fromkeys(r for r, _ in left):
                mine = [c for r, c in left if r == row]
                where.append(row if set(mine) >= set(columns) else f"{row} ({', '.join(mine)})")
            parts.append(f"{reason[0].upper()}{reason[1:].rstrip('.')}: {'; '.join(where)}")
        return "Empty cells. " + ". ".join(parts) + "." if parts else ""


# ----------------------------------------------------------------------------------- tables 1-3
TABLE_NUMBERS = {"1": "1", "2": "2", "3": "3", "extra": "E"}


def score_grid(table: ScoreTable, protocol: str, n_protocols: int, index: int) -> Grid:
    """One score table under one protocol: tasks in rows, methods (ours beside the paper's) in columns."""
    tasks, methods = table.tasks, table.methods
    paired = {m: any(r.paper is not None for r in table.rows if r.method == m) for m in methods}
    columns = [Column("Task", align="l")]
    if table.shows_data:
        columns += [Column("ours", "Data"), Column("D4RL", "Data")]
    for method in methods:
        name = display_name(method)
        columns += [Column("ours", name), Column("paper", name)] if paired[method] else [Column(name)]
    empty, partial = _Empty(), []
    rows: list[list[Cell] | Section] = []
    mean_label = _mean_label(tasks, [t for t in tasks if t in _scored_tasks(table, (protocol,))])
    for task in tasks + [MEAN_ROW]:
        label = mean_label if task == MEAN_ROW else task
        cells = [Cell(label)]
        if table.shows_data:
            cells += _data_cells(table, task, tasks, label, empty)
        by_method = {m: table.row(task, m) for m in methods}
        best_ours = _best(r.summary(protocol).mean for r in by_method.values() if r and r.summary(protocol))
        best_paper = _best(r.paper.mean for m, r in by_method.items() if r and r.paper and r.paper.mean is not None)
        for method, row in by_method.items():
            name = display_name(method)
            summary = row.summary(protocol) if row else None
            mark = ""
            if summary is None:
                empty.add(_why_no_score(row, task), label, name)
            elif row.planned and len(row.seeds) < row.planned and not row.is_mean:
                mark = PARTIAL
                partial.append(f"{task} ({name}: {len(row.seeds)} of {row.planned} seeds)")
            cells.append(Cell(_value(summary), bold=_is(summary and summary.mean, best_ours), mark=mark))
            if paired[method]:
                paper = row.paper if row else None
                if paper is None or paper.mean is None:
                    empty.add(f"{row.paper_note if row and row.paper_note else 'not in the paper'} (paper)", label, name)
                cells.append(Cell(_paper(paper), bold=_is(paper and paper.mean, best_paper)))
        rows.append(cells)
    labels = [*tasks, mean_label]
    footnotes = [f for f in (empty.footnote(labels, [display_name(m) for m in methods]),) if f]
    if partial:
        footnotes.append(f"{PARTIAL} Fewer seeds than planned: {'; '.join(partial)}.")
    footnotes += table.footnotes
    footnotes.append(_mean_note(table))
    number = TABLE_NUMBERS.get(table.key, table.key)
    if n_protocols > 1:
        number += "abcdefgh"[index]
    caption = (f"{table.caption} Protocol {PROTOCOL_LABELS[protocol]!r}: {PROTOCOL_TEXT[protocol]} "
               f"Normalised score, {_seeds(table)}; best per task in bold. {_data_source(table)}")
    return Grid(number, f"{table.title} (protocol: {PROTOCOL_LABELS[protocol]})", caption, columns, rows,
                rules={len(rows) - 1}, footnotes=footnotes, key=f"table{table.key}-{protocol}")


def _scored_tasks(table: ScoreTable, protocols: Sequence[str]) -> set[str]:
    """The tasks with a run scored under any of the protocols; the others' rows hold the paper's numbers only."""
    return {r.task for r in table.rows if not r.is_mean for p in protocols if r.summary(p) is not None}


def _mean_label(tasks: list[str], measured: list[str]) -> str:
    """The mean row's count is of the tasks it averages: a table whose paper-only rows (the paper's ablation's
    door tasks) have no run says over how many of its rows the measured means are."""
    of = f"{len(measured)} of " if measured and len(measured) < len(tasks) else ""
    return f"mean ({of}{len(tasks)} task{'' if len(tasks) == 1 else 's'})"


def _data_cells(table: ScoreTable, task: str, tasks: list[str], label: str, empty: _Empty) -> list[Cell]:
    if task == MEAN_ROW:
        mine = [table.data[t].mean for t in tasks if table.data.get(t) and table.data[t].mean is not None]
        theirs = [table.data[t].d4rl_mean for t in tasks if table.data.get(t) and table.data[t].d4rl_mean is not None]
        ours = fmt(sum(mine) / len(mine)) if len(mine) == len(tasks) and mine else ""
        d4rl = fmt(sum(theirs) / len(theirs)) if len(theirs) == len(tasks) and theirs else ""
    else:
        data = table.data.get(task)
        ours = "" if data is None or data.mean is None else (
            fmt(data.mean) if data.std is None else f"{data.mean:.1f} ± {data.std:.1f}")
        d4rl = "" if data is None or data.d4rl_mean is None else fmt(data.d4rl_mean)
    data = table.data.get(task)
    if task == MEAN_ROW:  # empty because some task's cell is: say so with that task's reason
        data = next((table.data[t] for t in tasks if table.data.get(t) and table.data[t].note), data)
    if not ours:
        empty.add(data.note if data is not None and data.note else "not every task's data has return statistics",
                  label, "Data")
    if not d4rl:
        empty.add(data.note if data is not None and data.note and data.mean is None
                  else "D4RL's dataset statistics not recorded", label, "D4RL")
    return [Cell(ours), Cell(d4rl)]


def _why_no_score(row: ScoreRow | None, task: str) -> str:
    if row is None:
        return "not run"
    return MISSING_RUN if row.runs_missing else row.note or "no result"


def _best(values) -> float | None:
    """The value to set in bold: the highest, unless nothing differs (one value, or all tied)."""
    values = [v for v in values if v is not None]
    return max(values) if len(set(values)) > 1 else None


def _is(value, best) -> bool:
    return best is not None and value is not None and value == best


def _seeds(table: ScoreTable) -> str:
    return spread_text([len(r.seeds) for r in table.rows if not r.is_mean and r.seeds])


def env_versions_note(datasets: Mapping[str, Any]) -> str:
    """The footnote of D4RL's own MuJoCo data, made on other environment versions than those evaluated here ("" if none)."""
    return versions_note([task for task, info in datasets.items() if info.d4rl_data])


def _data_source(table: ScoreTable) -> str:
    if not table.data:
        return ""
    generated = [t for t, d in table.data.items() if d.generated]
    recollected = [t for t, d in table.data.items() if d.d4rl_data is False]
    if not generated and not recollected:
        return "Data: D4RL's datasets."
    kinds = [f"generated locally by the D4RL protocol ({', '.join(generated)})"] if generated else []
    kinds += [f"Minari's re-collection on Gymnasium v5, not D4RL's ({', '.join(recollected)})"] if recollected else []
    return (f"Data: {'; '.join(kinds)}; the paper trained on D4RL's. "
            "Data = the mean normalised episode return of the data trained on (ours) and of D4RL's dataset.")


def _mean_note(table: ScoreTable) -> str:
    sources = {r.paper_source for r in table.rows if r.is_mean and r.paper_source}
    paper = f" The paper's mean: {'; '.join(sorted(sources))}." if sources else ""
    return f"Mean row: the mean over the tasks each method has results on.{paper}"


def score_grids(table: ScoreTable, protocols: list[str]) -> list[Grid]:
    """The table under each protocol; the later ones refer to the first for what they share with it."""
    grids = [score_grid(table, p, len(protocols), i) for i, p in enumerate(protocols)]
    first = grids[0]
    # Tasks the profile did not run have the same (paper-only) row under every protocol: shown once.
    unrun = set(table.tasks) - _scored_tasks(table, protocols)
    for grid, protocol in zip(grids[1:], protocols[1:]):
        grid.caption = (f"As table {first.number}, under protocol {PROTOCOL_LABELS[protocol]!r}: "
                        f"{PROTOCOL_TEXT[protocol]}")
        if unrun:
            grid.rows = [r for r in grid.rows if isinstance(r, Section) or r[0].text not in unrun]
            grid.rules = {len(grid.rows) - 1}
            grid.caption += f" The paper-only rows ({', '.join(t for t in table.tasks if t in unrun)}) are in table {first.number}."
        grid.footnotes = [f for f in grid.footnotes if f not in first.footnotes]
    return grids


# ----------------------------------------------------------------------------------- table 4
def energy_grid(tables: list[EnergyTable]) -> Grid:
    """Table 4: components in rows, methods in columns (ours beside the paper's), one row group per task."""
    methods = list(dict.fromkeys(m for t in tables for m in t.methods))
    paired = {m: any(c.paper is not None for t in tables for (_, method), c in t.cells.items() if method == m)
              for m in methods}
    columns = [Column("Component", align="l")]
    for method in methods:
        name = display_name(method)
        columns += [Column("ours", name), Column("paper", name)] if paired[method] else [Column(name)]
    rows: list[list[Cell] | Section] = []
    rules, empty, footnotes = set(), _Empty(), []
    for table in tables:
        note = "" if table.comparable else f" (the paper columns: {ENERGY_TASK}'s)"
        rows.append(Section(f"{table.task}{note}"))
        for component in ENERGY_COMPONENTS:
            if component == "total":
                rules.add(len(rows))
            cells = [Cell(component)]
            for method in methods:
                cell = table.cells.get((component, method))
                cells.append(_energy_cell(table, component, method, empty))
                if paired[method]:
                    cells.append(Cell("" if cell is None else _paper(cell.paper)))
            rows.append(cells)
        if table.reductions:
            cells = [Cell(SAVING_LABEL)]
            for method in methods:
                mine = table.reductions.get(method)
                cells.append(Cell("" if mine is None else fmt_saving(mine)))
                if paired[method]:
                    cells.append(Cell(paper_saving() if method in table.reductions else ""))
            rows.append(cells)
    footnote = empty.footnote([t.task for t in tables], [display_name(m) for m in methods])
    footnotes += [footnote] if footnote else []
    footnotes += list(dict.fromkeys(note for t in tables for note in t.footnotes))
    footnotes.append("Paper cells not shown: the paper's table 4 has no such value (BC and the ablation are "
                     f"not in it). {SAVING_NOTE}")
    caption = (f"Theoretical inference energy per component (µJ per inference, paper eq. 14), {_energy_seeds(tables)}, "
               f"beside the paper's table 4, which reports {ENERGY_TASK} only.")
    return Grid("4", "Table 4: energy per component", caption, columns, rows, rules, footnotes, key="table4")


def energy_totals_grid(tables: list[EnergyTable]) -> Grid:
    """Table 4b: one row per task, each method's total and each SDMB reading's saving vs PSSA.

    The appendix shows table 4's component rows for the paper's own task only and this for every
    task, so that it stays within its pages at nine tasks; tables.md keeps every task's components.
    """
    methods = list(dict.fromkeys(m for t in tables for m in t.methods))
    savings = list(dict.fromkeys(m for t in tables for m in t.reductions))
    columns = [Column("Task", align="l")] + [Column(display_name(m), "total (µJ)") for m in methods]
    columns += [Column(display_name(m), SAVING_LABEL) for m in savings]
    rows: list[list[Cell] | Section] = []
    empty = _Empty()
    for table in tables:
        cells = [Cell(table.task)]
        cells += [_energy_cell(table, "total", method, empty) for method in methods]
        for method in savings:
            mine = table.reductions.get(method)
            cells.append(Cell("" if mine is None else fmt_saving(mine)))
        rows.append(cells)
    paper = [Cell(f"paper ({ENERGY_TASK})")]
    for method in methods:
        value = next((c.paper for t in tables if (c := t.cells.get(("total", method))) is not None), None)
        paper.append(Cell(_paper(value) if value is not None else ""))
    paper += [Cell(paper_saving()) for _ in savings]
    rows.append(paper)
    footnote = empty.footnote([t.task for t in tables], [display_name(m) for m in methods])
    footnotes = [footnote] if footnote else []
    footnotes.append("Every task's components are in tables.md and in the energy figure; the paper's row is its "
                     f"table 4 ({ENERGY_TASK} only) and its abstract's {PAPER_ENERGY_REDUCTION_PCT}%.")
    caption = ("Theoretical inference energy per task: total µJ per inference and each SDMB reading's total against "
               f"PSSA's (paired by seed), {_energy_seeds(tables)}. {SAVING_NOTE}")
    return Grid("4b", "Table 4b: energy per task", caption, columns, rows, {len(rows) - 1}, footnotes,
                key="table4b")


SAVING_NOTE = (f"{SAVING_LABEL}: each SDMB reading's total energy below (or above) PSSA's, |100 (1 − its total / "
               f"PSSA's)|, paired by seed; the paper's {PAPER_ENERGY_REDUCTION_PCT}% below is its abstract's.")


def paper_saving() -> str:
    """The paper's claim in the same words: '49.7% below'."""
    return f"{fmt(PAPER_ENERGY_REDUCTION_PCT)}% {saving_words(PAPER_ENERGY_REDUCTION_PCT)}"


def _energy_seeds(tables: list[EnergyTable]) -> str:
    return spread_text([c.summary.n for t in tables for c in t.cells.values() if c.summary is not None])


def _energy_cell(table: EnergyTable, component: str, method: str, empty: _Empty) -> Cell:
    """Our µJ of one component and method; an empty cell, its reason noted for the footnote, where none was measured."""
    cell = table.cells.get((component, method))
    if cell is None or cell.summary is None:
        empty.add(_energy_reason(table, method), table.task, display_name(method))
        return Cell("")
    return Cell(fmt_energy(cell.summary))


def _energy_reason(table: EnergyTable, method: str) -> str:
    return MISSING_ENERGY if method in table.files_missing else table.notes.get(method) or "no energy measured"


# ----------------------------------------------------------------------------------- settings
def flatten(config: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"model": {"embed_dim": 128}} -> {"model.embed_dim": 128}."""
    out = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def format_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{}" if not value else str(dict(value))
    return "null" if value is None else str(value)


# Profile keys the method columns already show (resolved into each method's settings).
_PROFILE_KEYS_IN_METHODS = ("train", "evaluation", "overrides", "methods", "generation")


def hyperparameter_grid(params: Mapping[str, Any], profile_name: str) -> Grid:
    """Settings in rows, methods in columns; a value every method shares is stated once; overrides marked.

    params: {"methods": {method: settings}, "profile": the profile's own block, and any other
    blocks (generation, energy, ...)}, as `sdmb appendix` passes them; keys it lacks are skipped.
    """
    methods_block = params.get("methods") if isinstance(params.get("methods"), Mapping) else {}
    methods = [m for m, s in methods_block.items() if isinstance(s, Mapping)]
    profile = params.get("profile") if isinstance(params.get("profile"), Mapping) else {}
    width = max(1, len(methods))
    columns = [Column("Setting", align="l")] + [Column(display_name(m), align="l") for m in methods]
    if not methods:
        columns.append(Column("Value", align="l"))
    rows: list[list[Cell] | Section] = []
    set_by_profile = _profile_keys(profile, methods)
    if methods:
        flat = {m: flatten(methods_block[m]) for m in methods}
        keys = sorted(dict.fromkeys(k for m in methods for k in flat[m]), key=_setting_order)
        shared = [k for k in keys if all(k in flat[m] for m in methods)
                  and len({format_value(flat[m][k]) for m in methods}) == 1]
        if len(methods) > 1 and shared:
            rows.append(Section("Shared by every method"))
            for key in shared:
                marked = any(key in set_by_profile[m] for m in methods)
                rows.append([Cell(key), Cell(format_value(flat[methods[0]][key]), mark=OVERRIDE if marked else "",
                                             span=width)])
        rest = [k for k in keys if k not in shared or len(methods) == 1]
        if rest:
            rows.append(Section("Per method"))
            for key in rest:
                rows.append([Cell(key)] + [
                    Cell(format_value(flat[m][key]) if key in flat[m] else "",
                         mark=OVERRIDE if key in flat[m] and key in set_by_profile[m] else "")
                    for m in methods])
    others = {k: v for k, v in params.items() if k not in ("methods", "profile")}
    others = {"profile": {k: v for k, v in profile.items() if k not in _PROFILE_KEYS_IN_METHODS}, **others}
    for block, values in others.items():
        entries = _block_entries(block, values)
        if entries:
            rows.append(Section("General" if block == "" else block.replace("_", " ").capitalize()))
            rows += [[Cell(k), Cell(v, span=width)] for k, v in entries]
    footnotes = [f"{OVERRIDE} Set by profile '{profile_name}' (its train / evaluation blocks or its overrides); "
                 "unmarked values are params.yaml's reference hyperparameters. Empty: the setting does not "
                 "apply to that method."] if methods else []
    return Grid("A2", "Hyperparameters", f"Hyperparameters of profile '{profile_name}', as the runs used them.",
                columns, rows, footnotes=footnotes, key="hyperparameters")


_SETTING_GROUPS = ("model", "train", "evaluation")


def _setting_order(key: str) -> int:
    """Model settings first, then training, then evaluation, then the rest (sorted is stable)."""
    group = key.partition(".")[0]
    return _SETTING_GROUPS.index(group) if group in _SETTING_GROUPS else len(_SETTING_GROUPS)


def _profile_keys(profile: Mapping[str, Any], methods: list[str]) -> dict[str, set[str]]:
    """Per method, the flattened keys the profile sets (over the reference values)."""
    common = set(flatten({k: profile[k] for k in ("train", "evaluation") if isinstance(profile.get(k), Mapping)}))
    overrides = profile.get("overrides") if isinstance(profile.get("overrides"), Mapping) else {}
    return {m: common | set(flatten(overrides.get(m) or {})) for m in methods}


def _block_entries(block: str, values: Any) -> list[tuple[str, str]]:
    """A block's settings as (key, value); per-domain blocks (generation) state shared values once."""
    if not isinstance(values, Mapping):
        return [(block, format_value(values))]
    parts = {k: v for k, v in values.items()}
    if parts and all(isinstance(v, Mapping) for v in parts.values()) and block == "generation":
        flat = {d: flatten(v) for d, v in parts.items()}
        keys = list(dict.fromkeys(k for f in flat.values() for k in f))
        out = []
        for key in keys:
            seen = {d: format_value(f[key]) for d, f in flat.items() if key in f}
            text = next(iter(seen.values())) if len(set(seen.values())) == 1 and len(seen) == len(flat) else \
                "; ".join(f"{d}: {v}" for d, v in seen.items())
            out.append((key, text))
        return [("domains", ", ".join(flat))] + out
    return [(k, format_value(v)) for k, v in flatten(parts).items()]


# ----------------------------------------------------------------------------------- datasets, aggregates
def dataset_grid(report) -> Grid:
    """Each task's data: where it came from, its hash and size, its mean return beside D4RL's, its reference."""
    columns = [Column("Task", align="l"), Column("Source", align="l"), Column("Dataset id(s)", align="l"),
               Column("sha256", align="l"), Column("Episodes"), Column("Steps"), Column("Return (norm.)"),
               Column("D4RL's"), Column("Reference [min, max]", align="l")]
    rows, unavailable, missing = [], [], False
    for task, info in report.datasets.items():
        reason = report.plan.unavailable.get(task)
        if reason:
            rows.append([Cell(task), Cell("unavailable"), *[Cell() for _ in columns[2:]]])
            unavailable.append(f"{task}: {reason}")
            continue
        reference = "" if not info.reference else "[" + ", ".join(f"{float(x):.1f}" for x in info.reference) + "]"
        mine, d4rl = (info.returns or {}).get("normalized_mean"), (info.d4rl or {}).get("normalized_mean")
        missing = missing or mine is None
        rows.append([Cell(task), Cell(info.source_label), Cell(", ".join(info.ids)), Cell((info.sha256 or "")[:12]),
                     Cell("" if info.episodes is None else str(info.episodes)),
                     Cell("" if info.steps is None else str(info.steps)),
                     Cell("" if mine is None else fmt(float(mine))), Cell("" if d4rl is None else fmt(float(d4rl))),
                     Cell(f"{reference} {info.reference_source or ''}".strip())])
    footnotes = ["Reference d4rl: D4RL's random / expert returns (d4rl/infos.py); dataset: the dataset's own random "
                 "policy / best behaviour policy. Return (norm.): the mean normalised episode return of the data."]
    levels = expert_levels_note(report.datasets)
    if levels:
        footnotes.append(levels)
    versions = env_versions_note(report.datasets)
    if versions:
        footnotes.append(versions)
    if missing:
        footnotes.append("Empty return cells: the runs were evaluated before the data's return statistics were "
                         "recorded (rerun `sdmb evaluate`).")
    if unavailable:
        footnotes.append("Unavailable: " + "; ".join(unavailable) + ".")
    return Grid("A1", "Datasets", "The datasets the runs trained on.", columns, rows, footnotes=footnotes,
                key="datasets")


def expert_levels_note(datasets: Mapping[str, Any]) -> str:
    """'Expert level: ...' for each dataset with an expert half; "" where none has one."""
    levels = [expert_level_note(task, info.expert_level) for task, info in datasets.items() if info.expert_level]
    return "Expert level: " + "; ".join(levels) + "." if levels else ""


def expert_level_note(task: str, level: Mapping[str, Any]) -> str:
    """Whose expert a medium-expert task's expert half is: D4RL's level, or the best its learner's budget reached."""
    policy = level.get("policy") or {}
    verdict = "reached" if level.get("reached") else (
        f"not reached: the best policy of {policy.get('learner_steps', '?')} {str(policy.get('algorithm', '')).upper()} "
        f"learner steps (its step {policy.get('step', '?')}) stands in for D4RL's expert")
    return (f"{task}, expert half {fmt(float(level['return_mean']))} (norm. {fmt(float(level['normalized_mean']))}) "
            f"against {level['target_source']} {fmt(float(level['target_return']))} "
            f"(norm. {fmt(float(level['target_normalized']))}), {verdict}")


def aggregate_grid(report, interval_text, improvement_text) -> Grid:
    """The rliable aggregates of every protocol in one table: a row group per protocol."""
    first = next(iter(report.aggregates.values()), None)
    names = list(next(iter(first.estimates.values()))) if first and first.estimates else []
    columns = [Column("Method", align="l"), Column("Runs/task")] + [Column(n) for n in names]
    rows, notes = [], []
    for protocol, agg in report.aggregates.items():
        rows.append(Section(f"Protocol '{PROTOCOL_LABELS[protocol]}', {len(agg.tasks)} task(s): {', '.join(agg.tasks)}"))
        rows += [[Cell(display_name(m)), Cell(str(agg.runs_per_task[m])),
                  *(Cell(interval_text(agg.estimates[m][n])) for n in names)] for m in agg.methods]
        rows += [[Cell(f"P({display_name(x)} > {display_name(y)})"), Cell(""), Cell(improvement_text(i)),
                  *(Cell("") for _ in names[1:])] for (x, y), i in agg.improvement.items()]
        notes += [f"{PROTOCOL_LABELS[protocol]}: {display_name(m)} not aggregated ({why})" for m, why in agg.excluded.items()]
        notes += [f"{PROTOCOL_LABELS[protocol]}: {t} left out ({why})" for t, why in agg.dropped.items()]
    caption = ("Aggregate scores (rliable's estimators): point estimate [95% stratified-bootstrap CI] over all runs of "
               f"the common tasks, {report.bootstrap_reps} replicates, seed {report.bootstrap_seed}; optimality gap with "
               "gamma = 100; P(X > Y) in its IQM column.")
    footnotes = ["; ".join(notes) + "."] if notes else []
    return Grid("A3", "Aggregate statistics", caption, columns, rows, footnotes=footnotes, key="aggregates")
