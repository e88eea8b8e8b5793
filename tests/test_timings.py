"""`sdmb timings`: the stage sums a README's "Measured" section quotes, read from Snakemake's benchmark files."""

from pathlib import Path

from sdmb.core.layout import Paths
from sdmb.pipeline.timings import CPU_NOTE, stage_times, timings_markdown

HEADER = "s\th:m:s\tmax_rss\tmax_vms\tmax_uss\tmax_pss\tio_in\tio_out\tmean_load\tcpu_time\n"


def bench(path: Path, wall: float, cpu: float) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(HEADER + f"{wall}\t0:00:00\t1\t1\t1\t1\t0\t0\t90\t{cpu}\n")


def test_stages_are_summed_in_pipeline_order_and_training_is_split_by_method(tmp_path):
    paths = Paths(tmp_path)
    bench(paths.results / "logs/behaviour-hopper.benchmark.tsv", 254.0, 225.0)
    bench(paths.results / "logs/dataset-hopper-medium.benchmark.tsv", 46.0, 45.0)
    for seed, wall in enumerate((200.0, 240.0)):
        bench(paths.results / f"runs/hopper-medium/pssa/seed{seed}/train.benchmark.tsv", wall, wall - 10)
        bench(paths.results / f"runs/hopper-medium/pssa/seed{seed}/evaluate.benchmark.tsv", 40.0, 14.4)
    stages = {s.stage: s for s in stage_times(paths)}
    assert list(stages) == ["behaviour", "dataset", "evaluate", "train (pssa)"]
    assert (stages["train (pssa)"].jobs, stages["train (pssa)"].wall_s, stages["train (pssa)"].longest_s) == (2, 440.0, 240.0)
    table = timings_markdown(paths)
    assert "| **all jobs** | 6 | 820 | 254 | 719 |" in table
    assert table.endswith(CPU_NOTE)  # the CPU column is a lower bound, and the table says so


def test_a_tree_without_benchmarks_says_what_to_run(tmp_path):
    assert "run the profile with Snakemake first" in timings_markdown(Paths(tmp_path))
