"""`dvc plots show` with no network: .dvc/config's page template inlines Vega (sdmb/pipeline/dvc_plots.py).

DVC's own page loads Vega, Vega-Lite and vega-embed from a CDN, so offline its views are blank. The
committed template carries the pinned bundles; the slow test draws the frozen profile's committed
views with it in headless Chromium, the network off, and checks the screenshot is not blank, while
DVC's own page, in the same browser, stays blank (so the browser had no network to hide a failure).
"""

import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from smoke_repo import ROOT, run_in

from sdmb.pipeline.config import load_params
from sdmb.pipeline.dvc_plots import OFFLINE_TEMPLATE, VEGA_BUNDLES, check_bundle, inlined_bundles, offline_page, plot_definitions
from sdmb.pipeline.stages import resolve

DRAWN = 20_000  # non-white pixels: the four views draw ~10x that; a blank page has none
NO_NETWORK = "--proxy-server=127.0.0.1:9"  # every request goes to a closed port (file:// is not proxied)


def _template() -> str:
    with open(ROOT / ".dvc" / OFFLINE_TEMPLATE, encoding="utf-8", newline="") as page:  # each bundle byte for byte
        return page.read()


def test_the_offline_template_is_the_pinned_bundles_inlined_and_dvcs_default():
    page = _template()
    bundles = inlined_bundles(page)
    assert [(name, version) for name, (version, _) in bundles.items()] == [(b.package, b.version) for b in VEGA_BUNDLES]
    for bundle in VEGA_BUNDLES:
        check_bundle(bundle, bundles[bundle.package][1])
    assert page == offline_page({name: code for name, (_, code) in bundles.items()})
    assert "{scripts}" not in page and "{plot_divs}" in page  # DVC's CDN links left out, its plots put in
    assert run_in(["dvc", "config", "plots.html_template"], ROOT).stdout.strip() == OFFLINE_TEMPLATE


@pytest.fixture(scope="module")
def chromium() -> str:
    """Chromium, installed from Debian's packages where it is missing (apt-get as root)."""
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found:
        return found
    if not shutil.which("apt-get") or os.geteuid() != 0:
        pytest.skip("no chromium here, and no apt-get as root to install it (`apt-get install chromium`)")
    start, lock = time.monotonic(), ["-o", "DPkg::Lock::Timeout=600"]
    for cmd in (["apt-get", *lock, "update", "-qq"],
                ["apt-get", *lock, "install", "-y", "-qq", "--no-install-recommends", "chromium"]):
        subprocess.run(cmd, check=True, capture_output=True, env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"})
    print(f"chromium installed in {time.monotonic() - start:.0f} s")
    return shutil.which("chromium")


def _non_white(chromium: str, html: Path, shot: Path) -> int:
    subprocess.run([chromium, "--headless", "--disable-gpu", "--no-sandbox", NO_NETWORK, "--hide-scrollbars",
                    f"--user-data-dir={shot.parent / 'profile'}", "--window-size=1600,2000",
                    "--virtual-time-budget=5000", f"--screenshot={shot}", html.as_uri()],
                   check=True, capture_output=True, timeout=120)
    from PIL import Image

    pixels = Image.open(shot).convert("L").getdata()
    return sum(1 for p in pixels if p < 240)


@pytest.mark.slow
def test_dvc_plots_show_draws_the_frozen_views_in_headless_chromium_with_no_network(chromium, tmp_path):
    params = load_params(ROOT / "params.yaml")
    profile, paths = resolve(params, None)
    repo = tmp_path / "repo"
    shutil.copytree(ROOT / paths.views, repo / paths.views)  # the committed views, nothing else
    run_in(["dvc", "init", "--no-scm", "-q"], repo)
    shutil.copytree(ROOT / ".dvc" / "plots", repo / ".dvc" / "plots", dirs_exist_ok=True)
    configured = run_in(["dvc", "config", "plots.html_template"], ROOT).stdout.strip()  # the repository's setting
    run_in(["dvc", "config", "plots.html_template", configured], repo)
    views = [d for d in plot_definitions(paths, list(profile.methods)) if isinstance(d, dict)]  # Vega only, no PNG
    (repo / "dvc.yaml").write_text(yaml.safe_dump({"plots": views}))
    default = tmp_path / "dvc-default.html"
    from dvc_render.html import PAGE_HTML

    default.write_text(PAGE_HTML)
    run_in(["dvc", "plots", "show", "-o", str(tmp_path / "offline")], repo)
    run_in(["dvc", "plots", "show", "--html-template", str(default), "-o", str(tmp_path / "cdn")], repo)
    drawn = _non_white(chromium, tmp_path / "offline" / "index.html", tmp_path / "offline.png")
    blank = _non_white(chromium, tmp_path / "cdn" / "index.html", tmp_path / "cdn.png")
    assert blank < 100, f"DVC's own page drew {blank} pixels: the browser reached the network"
    assert drawn > DRAWN, f"the offline page drew {drawn} non-white pixels: Vega did not draw"
