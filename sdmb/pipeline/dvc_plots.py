"""What `dvc plots show` and `dvc plots diff` draw: dvc.yaml's top-level `plots:` and their templates.

The views are long-form CSVs the tables stage writes (sdmb/reports/plot_views.py). DVC's own
templates colour by revision only, which cannot tell five methods apart, so each plot has a
small Vega-Lite template in .dvc/plots/ (where DVC looks for custom templates): colour =
method, one panel per task, the mean over seeds; a second revision in `dvc plots diff` is drawn
dashed (lines) or with another marker (points). DVC fills the `<DVC_METRIC_*>` anchors: the data,
the x and y fields, the title and the axis labels given below.

DVC's page loads Vega, Vega-Lite and vega-embed from a CDN, so offline its views stay blank.
.dvc/config's `plots.html_template` names instead .dvc/plots/offline.html: DVC's page with the
three bundles inlined, as npm publishes them (`VEGA_BUNDLES`, pinned by sha256; BSD-3-Clause,
.dvc/plots/vendor/), so `dvc plots show` draws every view with no network, and the page it writes
stands alone. `tools/vendor-vega` makes the template anew from `npm pack`.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path

from sdmb.core.errors import UserError
from sdmb.core.io import write_text
from sdmb.models.methods import builtin_methods, get_method
from sdmb.reports.figures import color

VEGA_LITE = "https://vega.github.io/schema/vega-lite/v5.json"
ANCHOR = "<DVC_METRIC_{}>"
OFFLINE_TEMPLATE = "plots/offline.html"  # under .dvc/, where .dvc/config's plots.html_template is read from


@dataclass(frozen=True)
class Bundle:
    """A minified script of an npm package, as `npm pack <package>@<version>` publishes it."""

    package: str
    version: str
    file: str  # in the package's tarball, under package/
    sha256: str


VEGA_BUNDLES = (  # the order the page loads them: vega-embed needs vega and vega-lite
    Bundle("vega", "5.33.1", "build/vega.min.js", "463f3db6a40b20e9747b4ed38f37ed0add508838f9141b1cf8366784b07b30c8"),
    Bundle("vega-lite", "5.23.0", "build/vega-lite.min.js", "58c27358e26f2d319cf62f45bc17a4c8362f08645001df2ec8d341eee4097c7f"),
    Bundle("vega-embed", "6.29.0", "build/vega-embed.min.js", "12d02acfbe3ec59ef9a37dd4822a2e04e2961b5bbb671bbe661d2221715b99da"),
)
_INLINED = re.compile(r"<script>/\* (?P<package>[\w-]+) (?P<version>[\d.]+) .*? \*/\n(?P<code>.*?)</script>", re.S)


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



# ------------------------------------------------------------------------------ the offline page
def offline_page(code: dict[str, str]) -> str:
    """DVC's plot page (dvc_render's PAGE_HTML) with `code` (package -> its bundle) inlined in place of its
    `{scripts}`, the CDN links, which the page then leaves out; `{plot_divs}` is where DVC puts the plots."""
    scripts = "\n".join(f"<script>/* {b.package} {b.version} (npm), BSD-3-Clause: .dvc/plots/vendor/LICENSE */\n"
                         f"{code[b.package]}</script>" for b in VEGA_BUNDLES)  # each file verbatim
    return ("<!DOCTYPE html>\n<html>\n<head>\n{refresh_tag}\n<meta charset=\"utf-8\">\n<title>DVC Plot</title>\n"
            f"{scripts}\n<style>\n  table {{ border-spacing: 15px; }}\n</style>\n</head>\n<body>\n{{plot_divs}}\n"
            "</body>\n</html>\n")


def inlined_bundles(page: str) -> dict[str, tuple[str, str]]:
    """package -> (version, code) of each bundle inlined in an offline page."""
    return {m["package"]: (m["version"], m["code"]) for m in _INLINED.finditer(page)}


def check_bundle(bundle: Bundle, code: str) -> None:
    """Refuse a bundle whose content is not the one pinned."""
    digest = hashlib.sha256(code.encode()).hexdigest()
    if digest != bundle.sha256:
        raise UserError(f"{bundle.package} {bundle.version} ({bundle.file}) has sha256 {digest}, not the pinned "
                        f"{bundle.sha256}: pin the new one in sdmb/pipeline/dvc_plots.py VEGA_BUNDLES if it is meant.")
