"""The LaTeX appendix: settings, tables 1-4 in the paper's layouts, energy, aggregates and figure
grids, rendered from the same report (and the same layout grids) as tables.md.

Only packages of Debian's texlive-latex-base and -recommended are used (booktabs, graphicx,
caption, amsmath, geometry, array), so it compiles with a plain pdflatex; a table wider than
the text is scaled down to it rather than left overfull.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sdmb.core.errors import UserError
from sdmb.core.io import atomic_path
from sdmb.core.schema import Energy
from sdmb.core.validation import validate
from sdmb.reports.collect import PROTOCOL_LABELS, PROTOCOLS
from sdmb.reports.figures import Figure
from sdmb.reports.grids import (
                                OVERRIDE,
                                PARTIAL,
                                PROTOCOL_TEXT,
                                Cell,
                                Grid,
                                Section,
                                aggregate_grid,
                                dataset_grid,
                                energy_grid,
                                energy_totals_grid,
                                hyperparameter_grid,
                                score_grids,
                                )
from sdmb.reports.markdown import improvement_text, interval_text
from sdmb.reports.report import Report

_SPECIAL = {
    "\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{",
    "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "<": r"\textless{}",
    ">": r"\textgreater{}", "|": r"\textbar{}",
}
_UNICODE = {
    "±": r"$\pm$", "Δ": r"$\Delta$", "µ": r"$\mu$", "μ": r"$\mu$", "—": "---", "–": "--", "−": "-",
    "×": r"$\times$", "≥": r"$\geq$", "≤": r"$\leq$", "γ": r"$\gamma$", "λ": r"$\lambda$",
    "β": r"$\beta$", "α": r"$\alpha$", "τ": r"$\tau$", "’": "'", "‘": "`", "“": "``", "”": "''", "…": "...",
    "†": r"$^\dagger$",
}
_MARKS = {PARTIAL: r"$^\dagger$", OVERRIDE: r"$^{*}$"}

PREAMBLE = r"""\documentclass[10pt]{article}
\usepackage[margin=1.8cm]{geometry}
\usepackage{amsmath,array,booktabs,graphicx}
\usepackage[font=small,labelfont=bf,skip=3pt]{caption}
\captionsetup[table]{position=top}
\setlength{\tabcolsep}{3pt}
\setlength{\textfloatsep}{10pt plus 2pt minus 4pt}
\setlength{\floatsep}{8pt plus 2pt minus 2pt}
\setlength{\parskip}{2pt}
\setlength{\emergencystretch}{3em}
% A table numbered as in the paper (1a, 4, ...), not by a counter.
\newcommand{\tablenumber}[1]{\renewcommand{\thetable}{#1}}
% A tabular wider than the text is scaled down to it instead of running into the margin.
\newsavebox{\fitbox}
\newcommand{\fitwidth}[1]{\sbox{\fitbox}{#1}\ifdim\wd\fitbox>\linewidth
  \resizebox{\linewidth}{!}{\usebox{\fitbox}}\else\usebox{\fitbox}\fi}"""


# A one-letter symbol at time step t standing alone in prose ("R_t = return-to-go", "r_t"): set as math ($R_t$),
# not as the literal "R\_t"; identifiers and paths (max_episode_steps, a_t.py, x/r_t) are left as text.
_CODE = re.compile(r"`([^`\n]+)`")  # a markdown code span: "rerun `sdmb evaluate`" (not LaTeX's `quotes')
_SUBSCRIPTED = re.compile(r"(?<![\w/.\\-])([A-Za-z])_(t)(?![\w/-]|\.\w)")


def escape(text: Any) -> str:
    """Text safe in LaTeX: special characters escaped, known symbols as math, other non-ASCII as '?'.

    A slash may break a line after it, so that paths and dataset ids fit their columns.
    """
    spans = _CODE.split(str(text))  # [prose, code, prose, ...]: markdown's `code` spans set in typewriter
    return "".join(_escape_prose(span) if i % 2 == 0 else rf"\texttt{{{_escape_text(span)}}}"
                   for i, span in enumerate(spans))


def _escape_prose(text: str) -> str:
    pieces = _SUBSCRIPTED.split(text)  # [text, letter, subscript, text, ...]
    return "".join(_escape_text(piece) if i % 3 == 0 else (f"${piece}_" if i % 3 == 1 else f"{piece}$")
                   for i, piece in enumerate(pieces))


def _escape_text(text: str) -> str:
    out = []
    for char in text:
        if char in _SPECIAL:
            out.append(_SPECIAL[char])
        elif char == "/":  # let long paths and dataset ids break across lines
            out.append(r"/\allowbreak{}")
        elif char in _UNICODE:
            out.append(_UNICODE[char])
        elif ord(char) < 128:
            out.append(char)
        else:
            out.append("?")
    return "".join(out)


def _label(text: str) -> str:
    """A \\label key: letters, digits and hyphens only (escaped text breaks the .aux file)."""
    return "".join(c if c.isalnum() else "-" for c in text)


# ----------------------------------------------------------------------------- grids as tables
def _cell(cell: Cell) -> str:
    text = escape(cell.text)
    text = rf"\textbf{{{text}}}" if cell.bold and cell.text else text
    text += _MARKS.get(cell.mark, escape(cell.mark))
    return rf"\multicolumn{{{cell.span}}}{{l}}{{{text}}}" if cell.span > 1 else text


def _header(grid: Grid) -> list[str]:
    """One header row, or two where columns are paired: the group over a rule, its columns' labels below."""
    groups = grid.groups
    if all(span == 1 and not column.group for (_, span), column in zip(groups, grid.columns)):
        return [" & ".join(escape(c.label) for c in grid.columns) + r" \\"]
    upper, rules, lower, at = [], [], [], 1
    columns = iter(grid.columns)
    for group, span in groups:
        members = [next(columns) for _ in range(span)]
        if group:
            upper.append(rf"\multicolumn{{{span}}}{{c}}{{{escape(group)}}}")
            rules.append(rf"\cmidrule(lr){{{at}-{at + span - 1}}}")
            lower += [escape(m.label) for m in members]
        else:
            upper.append(escape(members[0].label))
            lower.append("")
        at += span
    return [" & ".join(upper) + r" \\", "".join(rules), " & ".join(lower) + r" \\"]


def render_grid(grid: Grid, floating: bool = False) -> str:
    """A grid as a booktabs table, numbered and captioned as the paper's, footnotes below.

    floating: let LaTeX place it at the top of a page (for a table too tall to sit in the text
    without leaving a gap); otherwise it stands where it is written.
    """
    spec = "".join(c.align for c in grid.columns)
    body = [rf"\begin{{tabular}}{{@{{}}{spec}@{{}}}}", r"\toprule", *_header(grid), r"\midrule"]
    for i, row in enumerate(grid.rows):
        if isinstance(row, Section):
            if i:
                body.append(r"\midrule")
            body.append(rf"\multicolumn{{{len(grid.columns)}}}{{@{{}}l}}{{\textit{{{escape(row.text)}}}}} \\")
            continue
        if i in grid.rules:
            body.append(r"\midrule")
        body.append(" & ".join(_cell(c) for c in row) + r" \\")
    body += [r"\bottomrule", r"\end{tabular}"]
    notes = ""
    if grid.footnotes:
        notes = "\n".join([r"\par\smallskip", r"\begin{minipage}{\linewidth}\raggedright\scriptsize",
                           " ".join(escape(f) for f in grid.footnotes), r"\end{minipage}"])
    caption = rf"{{{escape(grid.caption)}}}\label{{tab:{_label(grid.key or grid.number)}}}"
    return _block("table", floating, [rf"\tablenumber{{{escape(grid.number)}}}", caption, r"\fitwidth{%", *body, "}",
                                      notes])


def _block(kind: str, floating: bool, lines: list[str]) -> str:
    """A table or figure: a float, or a block in place that never splits across pages.

    lines[1] is the caption's argument, set with \\caption in a float and \\captionof in place.
    """
    first, caption, *rest = lines
    if floating:
        return "\n".join([rf"\begin{{{kind}}}[tbp]", r"\centering\scriptsize", first, r"\caption" + caption,
                          *rest, rf"\end{{{kind}}}"])
    return "\n".join([r"\par\medskip\noindent\begin{minipage}{\linewidth}\centering\scriptsize", first,
                      rf"\captionof{{{kind}}}" + caption, *rest, r"\end{minipage}\par\medskip"])


# ----------------------------------------------------------------------------- the document
def render_appendix(report: Report, params: Mapping[str, Any] | None, figures: list[Figure],
                    figures_dir: str | os.PathLike, out_path: str | os.PathLike,
                    sources: Mapping[str, str] | None = None) -> str:
    """The appendix's LaTeX. sources: what the text names as the tables' files (tables.md, tables.csv, ...)."""
    params = dict(params if params is not None else report.profile_config)
    sources = {"tables.md": "tables.md", "tables.csv": "tables.csv", "runs.csv": "runs.csv",
               "manifest.json": "manifest.json", **(sources or {})}
    parts = [
        PREAMBLE,
        r"\begin{document}",
        r"\appendix",
        rf"\section{{Reproduction with sdmb-bench (profile \texttt{{{escape(report.profile_name)}}})}}",
        rf"Generated by \texttt{{sdmb appendix}} from the same runs and numbers as \texttt{{{escape(sources['tables.md'])}}}; "
        rf"every number below is in \texttt{{{escape(sources['tables.csv'])}}} (long format) and every evaluation "
        rf"of every seed in \texttt{{{escape(sources['runs.csv'])}}}; the hashes of every input are in "
        rf"\texttt{{{escape(sources['manifest.json'])}}}.",
        _settings(report, params),
        _results(report),
        _energy(report, params),
        r"\subsection{Aggregate statistics}",
        render_grid(aggregate_grid(report, interval_text, improvement_text)) if report.aggregates
        else "No run has finished yet.",
        _figures(figures, figures_dir, out_path),
        r"\end{document}",
    ]
    return "\n\n".join(parts) + "\n"


def _settings(report: Report, params: Mapping[str, Any]) -> str:
    seeds = ", ".join(map(str, report.seeds)) or "none"
    # Each protocol's sentence without its full stop: they are joined by semicolons into one sentence.
    protocols = "; ".join(rf"\emph{{{escape(PROTOCOL_LABELS[p])}}}: {escape(PROTOCOL_TEXT[p].rstrip('.'))}"
                          for p in PROTOCOLS)
    return "\n\n".join([
        r"\subsection{Setup}",
        rf"Seeds {escape(seeds)} per task and method; evaluation episodes: {escape(report.episodes.text())}. "
        r"Normalised score $= 100\,(R - R_{\min}) / (R_{\max} - R_{\min})$, mean $\pm$ std over seeds "
        rf"(population std). Each score table is given under three protocols: {protocols}.",
        render_grid(dataset_grid(report)),
        render_grid(hyperparameter_grid(params, report.profile_name), floating=True),
    ])


def _results(report: Report) -> str:
    out = [r"\subsection{Results beside the paper}",
           "Tasks in rows, methods in columns, each reproduced score (ours) beside the paper's; the best per task "
           "in bold."]
    for table in report.tables:
        if not table.rows:
            out.append(rf"\paragraph{{{escape(table.title)}.}} No task of this table is in the profile. "
                       + escape(" ".join(table.footnotes)))
            continue
        out += [render_grid(g) for g in score_grids(table, list(PROTOCOLS))]
    return "\n\n".join(out)


def _energy(report: Report, params: Mapping[str, Any]) -> str:
    energy = validate(Energy, params.get("energy"), "energy")  # its defaults where params.yaml sets none
    e_mac, e_ac = energy.e_mac_pj, energy.e_ac_pj
    return "\n\n".join([
        r"\subsection{Energy}",
        "Following the paper's eq.~(14), the theoretical inference energy is "
        rf"$E = E_{{\mathrm{{MAC}}}}\cdot\#\mathrm{{MAC}} + E_{{\mathrm{{AC}}}}\cdot\#\mathrm{{SOP}}$ with "
        rf"$E_{{\mathrm{{MAC}}}} = {e_mac:g}$\,pJ and $E_{{\mathrm{{AC}}}} = {e_ac:g}$\,pJ (45\,nm, Horowitz 2014). "
        r"A layer whose input is spikes performs $\#\mathrm{SOP} = \text{firing rate} \times T \times$ its dense "
        "operations accumulates; a layer whose input is real-valued (the embedding, the prediction head and every "
        "DT layer) performs multiply-accumulates. Firing rates are measured on evaluation rollouts, not assumed.",
        *_energy_grids(report.energy),
    ])


def _energy_grids(tables) -> list[str]:
    """Table 4's components for the paper's task (else the first), and 4b's totals when there are more tasks."""
    shown = [t for t in tables if t.comparable] or tables[:1]
    grids = [render_grid(energy_grid(shown))]
    if len(tables) > len(shown):
        grids.append(render_grid(energy_totals_grid(tables)))
    return grids


def figure_folders(figures_dir: str | os.PathLike, tex_dir: str | os.PathLike) -> list[str]:
    """The figures' folder as seen from the .tex's folder and from each folder above it, up to the tree's root
    (the folder holding both) or, higher, the folder the appendix is written from (the repository's root).

    pdflatex resolves a graphic's relative path against the folder it runs in, not the .tex's, and cannot
    learn the .tex's folder: \\graphicspath lists these, so that `pdflatex paper/appendix.tex` from the root
    finds the figures as well as `pdflatex appendix.tex` in paper/. All relative: the file moves with the tree.
    """
    figures, folder = Path(figures_dir).resolve(), Path(tex_dir).resolve()
    ancestors = [folder, *folder.parents]
    tops = [Path(os.path.commonpath([figures, folder]))] + [Path.cwd().resolve()]
    top = max(ancestors.index(t) for t in tops if t in ancestors)
    return list(dict.fromkeys(Path(os.path.relpath(figures, a)).as_posix() + "/" for a in ancestors[:top + 1]))


def _figures(figures: list[Figure], figures_dir: str | os.PathLike, out_path: str | os.PathLike) -> str:
    out = [r"\subsection{Figures}"]
    folders = "".join(f"{{{folder}}}" for folder in figure_folders(figures_dir, Path(out_path).resolve().parent))
    if any(figure.path(figures_dir, "pdf").exists() for figure in figures):
        out.append(rf"\graphicspath{{{folders}}}")
    for figure in figures:
        pdf = figure.path(figures_dir, "pdf")
        if pdf.exists():
            graphic = rf"\includegraphics[width=\linewidth,height=0.2\textheight,keepaspectratio]{{{pdf.name}}}"
        else:
            graphic = rf"\fbox{{figure {escape(pdf.name)} not built: run \texttt{{sdmb tables}}}}"
        caption = rf"{{{escape(figure.title)}. {escape(figure.caption)}}}\label{{fig:{_label(figure.stem)}}}"
        out.append(_block("figure", True, [graphic, caption]))
    if not figures:
        out.append("No figure: no run has finished yet.")
    return "\n\n".join(out)


# ----------------------------------------------------------------------------- pdflatex
_OVERFULL = re.compile(r"^Overfull \\[hv]box \((\d+(?:\.\d+)?)pt too (?:wide|high)\)", re.M)
_PAGES = re.compile(r"Output written on .*? \((\d+) pages?")


@dataclass(frozen=True)
class Compiled:
    """What pdflatex made of the appendix."""

    pdf: Path
    pages: int
    overfull: list[float]  # points by which each overfull box overshoots
    log: str


def compile_pdf(tex_path: str | os.PathLike, pdf_path: str | os.PathLike | None = None,
                run_from: str | os.PathLike | None = None) -> Compiled | None:
    """Build the PDF (beside the .tex unless pdf_path says where) with pdflatex; None when pdflatex is absent.

    run_from: the folder pdflatex runs in (default: the .tex's), as a user might run it from the repository's root.
    Raises RuntimeError with the log's tail on a LaTeX error (a figure not found is one).
    """
    if shutil.which("pdflatex") is None:
        return None
    tex_path = Path(tex_path).resolve()
    if not tex_path.exists():
        raise UserError(f"there is no appendix at {tex_path}: write it first with `sdmb appendix`.")
    pdf = Path(pdf_path) if pdf_path is not None else tex_path.with_suffix(".pdf")
    folder = Path(run_from).resolve() if run_from is not None else tex_path.parent
    with tempfile.TemporaryDirectory() as build:
        for _ in range(2):  # cross-references settle on the second pass
            done = subprocess.run(
                ["pdflatex", "-interaction=nonstopmode", "-halt-on-error", f"-output-directory={build}",
                 os.path.relpath(tex_path, folder)],
                cwd=folder, capture_output=True, text=True, timeout=300,
            )
            if done.returncode != 0:
                tail = "\n".join(done.stdout.splitlines()[-25:])
                raise RuntimeError(f"pdflatex failed on {tex_path}:\n{tail}")
        log = (Path(build) / f"{tex_path.stem}.log").read_text(errors="replace")
        with atomic_path(pdf) as tmp:
            shutil.copyfile(Path(build) / f"{tex_path.stem}.pdf", tmp)
    pages = _PAGES.search(log)
    return Compiled(pdf, int(pages.group(1)) if pages else 0, [float(x) for x in _OVERFULL.findall(log)], log)
