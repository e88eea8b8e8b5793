"""The reference DT code stays the check (issue 40): the project's DT equals kzl/decision-transformer@e2d82e6's.

tools/dt-reference-check compares the two on equal weights and batches; docs/reproductions/dt-reference.json is its
committed result, checked here always. Where `transformers` and the reference are at hand (a checkout named by
DT_REFERENCE, or a git directory holding the commit named by DT_REFERENCE_MIRROR, by default this workplace's mirror
of the repository), the comparison is also run here, on fewer windows (~10 s).
"""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "dt-reference-check"
COMMITTED = ROOT / "docs" / "reproductions" / "dt-reference.json"
COMMIT = "e2d82e68f330c00f763507b3b01d774740bee53f"
TOLERANCE = 1e-5
SIZES = {(10, 64, 2, 1), (20, 128, 3, 1)}  # params.yaml's quick/mujoco DT, the reference's defaults
DEFAULT_MIRROR = "/work/.mirror/kzl+decision-transformer/repo"


def reference_arguments() -> list[str] | None:
    if os.environ.get("DT_REFERENCE"):
        return ["--reference", os.environ["DT_REFERENCE"]]
    mirror = Path(os.environ.get("DT_REFERENCE_MIRROR", DEFAULT_MIRROR))
    return ["--mirror", str(mirror)] if mirror.exists() else None


def recorded_differences(result: dict) -> dict[str, float]:
    """Every difference the result records as compared, read from its sections (not from the tool's own list)."""
    out = {}
    for m in result["models"]:
        out[f"{m['size']} actions"] = m["max_abs_diff"]
        out[f"{m['size']} act vs get_action"] = m["act_vs_get_action"]["max_abs_diff"]
    for b in result["batches"]:
        k = f"K{b['context_length']}"
        out |= {f"{k} {field}": value for field, value in b["max_abs_diff"].items()}
        out |= {f"{k} tail {field}": value for field, value in b["tail_windows"]["real_steps_max_abs_diff"].items()}
        out[f"{k} end to end"] = b["end_to_end_max_abs_diff"]
        statistics = b["state_statistics"]
        out[f"{k} states, reference statistics"] = statistics["states_max_abs_diff_with_the_reference_statistics"]
    for t in result["training"]:
        out[f"{t['size']} training loss"] = t["loss_max_abs_diff"]
        out[f"{t['size']} training weights"] = t["weights_max_abs_diff"]
        out[f"{t['size']} unused reference parameters moved"] = t["reference_unused_parameters_moved"]
    return out


def check(result: dict, windows: int) -> None:
    assert result["reference"]["repository"] == "kzl/decision-transformer"
    assert result["reference"]["commit"] == COMMIT and result["reference"]["short"] == "e2d82e6"
    assert result["tolerance"] <= TOLERANCE
    models = result["models"]
    assert {(m["context_length"], m["embed_dim"], m["n_layer"], m["n_head"]) for m in models} == SIZES
    assert all(m["windows"] >= windows for m in models)
    assert all(m["mapped_parameters"] > 0 and not m["initialisation"]["mismatched"] for m in models)
    assert {b["context_length"] for b in result["batches"]} == {k for k, *_ in SIZES}
    for b in result["batches"]:
        assert b["identical_windows_padded"] > 0, "the batches must include left-padded windows"
        assert b["max_abs_diff"]["timesteps"] == 0 and b["max_abs_diff"]["mask"] == 0
    assert len(result["training"]) == len(SIZES)
    for t in result["training"]:
        assert t["max_abs_update"] > 100 * max(t["weights_max_abs_diff"], TOLERANCE / 100), "the steps moved nothing"
    differences = recorded_differences(result)
    over = {name: value for name, value in differences.items() if not value <= TOLERANCE}
    assert not over, f"differences above {TOLERANCE:g}: {over}"
    assert result["passed"] is True
    assert result["max_abs_diff"] == pytest.approx(max(differences.values()), rel=0, abs=0)


def test_the_committed_comparison_names_e2d82e6_and_stays_within_tolerance():
    check(json.loads(COMMITTED.read_text()), windows=512)


def test_the_comparison_runs_again(tmp_path):
    arguments = reference_arguments()
    if arguments is None:
        pytest.skip("no reference: set DT_REFERENCE (a checkout of kzl/decision-transformer at e2d82e6) or "
                    "DT_REFERENCE_MIRROR (a git directory holding it); the committed result was checked")
    if importlib.util.find_spec("transformers") is None:
        pytest.skip("transformers is not installed: the committed result was checked")
    output = tmp_path / "dt-reference.json"
    run = subprocess.run([sys.executable, str(TOOL), *arguments, "--windows", "128", "--output", str(output)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    check(json.loads(output.read_text()), windows=128)
    assert "are equal within" in run.stdout


def test_a_reference_other_than_e2d82e6_is_refused(tmp_path):
    arguments = reference_arguments()
    if arguments is None or arguments[0] != "--mirror":
        pytest.skip("needs the reference's git directory (DT_REFERENCE_MIRROR)")
    archive = subprocess.run(["git", "--git-dir", arguments[1], "archive", COMMIT, "gym"], capture_output=True,
                             check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tmp_path)], input=archive, check=True)
    model = tmp_path / "gym" / "decision_transformer" / "models" / "decision_transformer.py"
    model.write_text(model.read_text().replace("action_tanh=True", "action_tanh=False"))
    run = subprocess.run([sys.executable, str(TOOL), "--reference", str(tmp_path)], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 2
    assert "is not the file of kzl/decision-transformer at e2d82e6" in run.stderr
    assert len(run.stderr.strip().splitlines()) == 1
