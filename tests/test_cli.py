"""The scemos command: data info output and user-facing errors."""

import pytest
from helpers import write_walk_dataset

from scemos_jax.cli import main


def test_data_info(tmp_path, capsys):
    write_walk_dataset(tmp_path / "walks")
    assert main(["data", "info", str(tmp_path / "walks")]) == 0
    out = capsys.readouterr().out
    rows = {
        line.split()[0]: line.split()[1:]
        for line in out.splitlines()
        if line.split() and line.split()[0] in ("train", "val", "test", "all")
    }
    # sequences, frames, hours, windows, scenes, texts, distinct texts
    assert rows["train"][:2] == ["2", "400"] and rows["train"][3] == "14" and rows["train"][4] == "1"
    assert rows["all"][:2] == ["6", "1200"]


def test_errors_name_the_file(tmp_path, capsys):
    assert main(["data", "info", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert "missing" in err and "dataset folder not found" in err
    with pytest.raises(SystemExit):
        main(["data", "nonsense"])
