"""The appendices compile with pdflatex: the frozen default profile's (committed) and the smoke
profile's (made by the README's smoke command), without LaTeX errors and without overfull boxes.

CI installs a minimal TeX (.ci/run); where pdflatex is absent these tests are skipped, saying so.
"""

import shutil
from pathlib import Path

import pytest

from sdmb.core.layout import Paths
from sdmb.pipeline.config import get_profile, load_params
from sdmb.reports.appendix import compile_pdf

ROOT = Path(__file__).resolve().parents[1]
OVERFULL_TOLERANCE_PT = 1.0  # overshoots this small are invisible; anything above fails
MAX_PAGES_FROZEN = 6  # issue 16: the quick profile's appendix fits in six pages

pytestmark = pytest.mark.skipif(shutil.which("pdflatex") is None,
                                reason="pdflatex is not installed (apt-get install texlive-latex-base "
                                       "texlive-latex-recommended; .ci/run does it where it can)")


def _check(compiled, max_pages: int | None = None):
    assert compiled.pdf.read_bytes()[:4] == b"%PDF"
    overfull = [points for points in compiled.overfull if points > OVERFULL_TOLERANCE_PT]
    assert overfull == [], f"overfull boxes (pt): {overfull}"
    if max_pages is not None:
        assert compiled.pages <= max_pages, f"{compiled.pages} pages, at most {max_pages}"


def test_frozen_default_profile_appendix_compiles_in_six_pages(tmp_path):
    params = load_params(ROOT / "params.yaml")
    paths = Paths(ROOT / Paths.for_profile(params, get_profile(params).name).root)
    _check(compile_pdf(paths.paper / "appendix.tex", tmp_path / "appendix.pdf"), MAX_PAGES_FROZEN)


def test_frozen_appendix_compiles_from_the_repository_root(tmp_path):
    """As a reader runs it from a clone's root (`pdflatex -output-directory=... paper/appendix.tex`): the figure
    paths hold wherever pdflatex runs from the .tex's folder or any folder above it up to the root."""
    params = load_params(ROOT / "params.yaml")
    paths = Paths(ROOT / Paths.for_profile(params, get_profile(params).name).root)
    _check(compile_pdf(paths.paper / "appendix.tex", tmp_path / "appendix.pdf", run_from=ROOT), MAX_PAGES_FROZEN)


@pytest.mark.slow
def test_smoke_profile_appendix_compiles(smoke_made_by_snakemake, tmp_path):
    params = load_params(smoke_made_by_snakemake / "params.yaml")
    paths = Paths(smoke_made_by_snakemake / Paths.for_profile(params, "smoke").root)
    _check(compile_pdf(paths.paper / "appendix.tex", tmp_path / "appendix.pdf"))
