"""The `simeval` console script as users run it, in a subprocess from the folder that holds their plugin modules:
import paths resolve from the working folder (as under `python -m simeval`), and a duck-typed predictor with only
`predict` runs."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# pip's console-script wrapper, as `pip install -e .` writes it into bin/ for [project.scripts] simeval
CONSOLE_SCRIPT = """#!{python}
import re
import sys
from simeval.app.cli import main
if __name__ == "__main__":
    sys.argv[0] = re.sub(r"(-script\\.pyw|\\.exe)?$", "", sys.argv[0])
    sys.exit(main())
"""

PLUGINS = {
    "duck_models.py": """
        import numpy as np
        from simeval.predictor import Prediction

        class Straight:  # no Predictor base, no num_parameters: only predict
            def predict(self, scenes):
                t = np.arange(1, 13) / 2.0
                return [Prediction(np.stack([np.zeros(12), s.target.speed_mps * t], 1)[None], np.ones(1))
                        for s in scenes]

        def make(**ignored):
            return Straight()
    """,
    "duck_metrics.py": """
        from simeval.metric import Metric

        class PeakSpeed(Metric):
            name = "peak_speed_mps"
            def compute(self, trace):
                return float(trace.ego_speed_mps.max())
    """,
}


@pytest.fixture(scope="module")
def console_script(tmp_path_factory) -> Path:
    """The environment's bin/simeval when the project is installed there, else the wrapper pip would write for it
    (the same sys.path: the script's folder first, never the working folder)."""
    installed = Path(sys.executable).parent / "simeval"
    if installed.is_file():
        return installed
    script = tmp_path_factory.mktemp("bin") / "simeval"
    script.write_text(CONSOLE_SCRIPT.format(python=sys.executable))
    script.chmod(0o755)
    return script


@pytest.fixture()
def plugin_folder(tmp_path) -> Path:
    for name, code in PLUGINS.items():
        (tmp_path / name).write_text(textwrap.dedent(code))
    return tmp_path


def _simeval(script: Path, cwd: Path, *argv: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(ROOT)  # the project itself, as the editable install's .pth gives it; not the cwd
    return subprocess.run([str(script), *argv], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


def test_a_predictor_plugin_in_the_working_folder(console_script, plugin_folder, small_dataroot):
    done = _simeval(console_script, plugin_folder, "nuscenes", "--model", "duck_models:make", "--no-baselines",
                    "--dataroot", str(small_dataroot), "--limit", "3", "--open-loop-only", "--out", "run")
    assert done.returncode == 0, done.stderr[-3000:]
    row = json.loads((plugin_folder / "run" / "metrics.json").read_text())["models"][-1]
    assert row["method"] == "duck_models:make" and row["params"] == 0 and row["samples"] == 3


def test_a_metric_plugin_in_the_working_folder(console_script, plugin_folder):
    done = _simeval(console_script, plugin_folder, "highway", "--model", "duck_models:make", "--baselines", "--episodes",
                    "1", "--backend", "local", "--metric", "duck_metrics:PeakSpeed", "--out", "hw")
    assert done.returncode == 0, done.stderr[-3000:]
    rows = [json.loads(line) for line in (plugin_folder / "hw" / "episodes.jsonl").read_text().splitlines()]
    assert [r["policy"] for r in rows] == ["duck_models:make"]  # no baselines
    assert rows[0]["peak_speed_mps"] > 0 and not rows[0].get("error")
