"""Every package's config loader names the file when it is missing or not TOML, in its own
exception type (the CLI prints that one line)."""

from __future__ import annotations

import pytest

from collector.config import load_config_file
from datasets.errors import SessionError
from labeler.config import load_config as load_label_config
from labeler.errors import LabelError
from training.config import load_config as load_train_config
from training.errors import TrainingError

LOADERS = [
    (load_label_config, LabelError),
    (load_config_file, SessionError),
    (load_train_config, TrainingError),
]


@pytest.mark.parametrize(("load", "error"), LOADERS)
def test_missing_and_broken_files_are_named(tmp_path, load, error):
    with pytest.raises(error, match=r"nope\.toml: config file not found"):
        load(tmp_path / "nope.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[label\nx = ")
    with pytest.raises(error, match=r"broken\.toml: not valid TOML"):
        load(broken)
