"""torch is imported only when training or predicting runs: the CLI and every other command
work where it is not installed, and `robolabel train` then says how to install it."""

from __future__ import annotations

import subprocess
import sys

PROBE = """
import sys
import robolabel, training.cli, training.config, training.shards, training.model_dir, benchmarks.train
assert "torch" not in sys.modules, "torch imported at module level"
"""

NO_TORCH = """
import sys
sys.modules["torch"] = None  # import torch now raises ImportError, as where it is missing
from typer.testing import CliRunner
from robolabel import app
r = CliRunner().invoke(app, ["train", "shards", "--out", "m"])
print(r.exit_code, r.output.strip())
"""


def test_no_torch_at_import():
    subprocess.run([sys.executable, "-c", PROBE], check=True)


def test_train_without_torch_is_one_line():
    r = subprocess.run([sys.executable, "-c", NO_TORCH], capture_output=True, text=True, check=True)
    code, _, message = r.stdout.strip().partition(" ")
    assert code == "1"
    assert message.startswith(
        "error: training needs PyTorch: `make setup` installs the CPU build (torch==2.13.0)"
    )
    assert len(message.splitlines()) == 1
