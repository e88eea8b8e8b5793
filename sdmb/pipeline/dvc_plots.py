"""What `dvc plots show` and `dvc plots diff` draw: dvc.yaml's top-level `plots:` and their templates.

The views are long-form CSVs the tables stage writes (sdmb/reports/plot_views.py). DVC's own
templates colour by revision only, which cannot tell five methods apart, so each plot has a
small Vega-Lite template in .dvc/plots/ (where DVC looks for custom templates): colour =
method, one panel per task, the mean over seeds; a second revision in `dvc plots diff` is drawn
dashed (lines) or with another marker (points). DVC fills the `<DVC_METRIC_*>` anchors: the data,
the x and y fields, the title and the axis labels given below.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from sdmb.core.errors import UserError
from sdmb.core.io import write_text
from sdmb.models.methods import builtin_methods, get_method
from sdmb.reports.figures import color

VEGA_LITE = "https://vega.github.io/schema/vega-lite/v5.json"
ANCHOR = "<DVC_METRIC_{}>"


@dataclass(frozen=True)
class Plot:
    name: str
    view: str  # a file of VIEWS
    template: str
    x: str
    y: str
    title: str
    x_label: str
    y_label: str


PLOTS = (
    Plot("learning-curves", "curves.csv", "sdmb-curves", "step", "score",
         "Learning curves: normalised score at each evaluation point, mean over seeds",
         "training step", "normalised score"),
    Plot("training-losses", "losses.csv", "sdmb-losses", "step", "value",
         "Training loss terms (loss = total; SDMB: mi_input, reward_nll, entropy_z), mean over seeds",
         "training step", "value"),
    Plot("firing-rates", "firing_rates.csv", "sdmb-firing-rates", "layer", "rate",
         "Firing rate per LIF layer at the final evaluation, mean over seeds",
         "layer", "firing rate (spikes per neuron per time step)"),
    Plot("score-vs-energy", "score_energy.csv", "sdmb-score-energy", "energy_uj", "score",
         "Final score (protocol 'last') against energy per inference, one point per seed",
         "energy per inference (µJ, log scale)", "normalised score (last)"),
)


def plot_definitions(paths, methods: list[str]) -> list:
    """dvc.yaml's top-level `plots:`: the Vega views over <results>/plots/, then the tables' own figures.

    DVC's page loads Vega from a CDN, so offline its Vega plots stay blank; the figures (PNG) are
    image plots, which the page shows as they are, offline too, and `dvc plots diff` side by side."""
    views = [
        {plot.name: {"template": plot.template, "x": plot.x, "y": {(paths.views / plot.view).as_posix(): plot.y},
                     "title": plot.title, "x_label": plot.x_label, "y_label": plot.y_label}}
        for plot in PLOTS
    ]
    return views + [(paths.figures / f"{name}.png").as_posix() for name in static_figures(methods)]


def static_figures(methods: list[str]) -> list[str]:
    """The figures `sdmb tables` draws for a profile of these methods (sdmb/reports/figures.py `figure_plan`)."""
    specs = [get_method(m) for m in methods]
    return ["curves", "aggregates", "profiles", *(["firing_rates"] if any(s.spiking for s in specs) else []),
            *(["energy"] if any(s.measures_energy for s in specs) else [])]


def _anchor(name: str) -> str:
    return ANCHOR.format(name.upper())


def _axis(name: str, type_: str, **more) -> dict:
    return {"field": _anchor(name), "type": type_, "title": _anchor(f"{name}_label"), **more}


def _method_color() -> dict:
    """The colours of results/figures/, so a method looks the same in every plot."""
    order = [spec.name for spec in builtin_methods()]
    return {"field": "method", "type": "nominal", "scale": {"domain": order, "range": [color(m) for m in order]}}


def _template(layer: dict, rows: tuple[str, str] | None = None, independent_y: bool = False) -> dict:
    """One panel per task (and per value of the field rows = (field, title)), coloured by method."""
    facet = {"column": {"field": "task", "type": "nominal", "title": None}}
    if rows:
        facet["row"] = {"field": rows[0], "type": "nominal", "title": rows[1]}
    template = {
        "$schema": VEGA_LITE,
        "title": _anchor("title"),
        "data": {"values": _anchor("data")},
        "facet": facet,
        "spec": {"width": 280, "height": 180, **layer},
    }
    if independent_y:
        template["resolve"] = {"scale": {"y": "independent"}}
    return template


def _mean_line(x_type: str, **x_more) -> dict:
    """The mean over seeds at each x, one line per method and revision."""
    return {
        "mark": {"type": "line", "point": True, "tooltip": True},
        "encoding": {
            "x": _axis("x", x_type, **x_more),
            "y": {**_axis("y", "quantitative"), "aggregate": "mean"},
            "color": _method_color(),
            "strokeDash": {"field": "rev", "type": "nominal", "title": "revision"},
        },
    }


def templates() -> dict[str, dict]:
    """Template name -> Vega-Lite spec with DVC's anchors."""
    return {
        "sdmb-curves": _template(_mean_line("quantitative"), rows=("target_rank", "target (1 = primary)")),
        "sdmb-losses": _template(_mean_line("quantitative"), rows=("term", "loss term"), independent_y=True),
        "sdmb-firing-rates": _template(_mean_line("nominal", sort=None, axis={"labelAngle": -60})),
        "sdmb-score-energy": _template({
            "mark": {"type": "point", "filled": True, "size": 60, "tooltip": True},
            "encoding": {
                "x": _axis("x", "quantitative", scale={"type": "log"}),
                "y": _axis("y", "quantitative"),
                "color": _method_color(),
                "shape": {"field": "rev", "type": "nominal", "title": "revision"},
            },
        }),
    }


def render_template(spec: dict) -> str:
    return json.dumps(spec, indent=2, ensure_ascii=False) + "\n"


def write_templates(dvc_dir: str | Path) -> list[Path]:
    """Write every template into <dvc_dir>/plots/, DVC's folder for custom plot templates."""
    dvc_dir = Path(dvc_dir)
    if not dvc_dir.is_dir():
        raise UserError(f"no DVC repository at {dvc_dir.parent.resolve()}: run `dvc init` there, then `sdmb dvc-yaml` again.")
    written = []
    for name, spec in templates().items():
        path = dvc_dir / "plots" / f"{name}.json"
        write_text(path, render_template(spec))
        written.append(path)
    return written

