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


def test_data_synth_records_its_text_setting(tmp_path):
    from scemos_jax.data.format import load_dataset

    for flag, want in (([], True), (["--no-distinct-texts"], False)):
        out = tmp_path / f"w{want}"
        assert main(["data", "synth", "--out", str(out), "--scenes", "3", "--sequences-per-scene", "1",
                     "--seconds", "8", "10", *flag]) == 0  # fmt: skip
        assert load_dataset(out).info["world"]["distinct_texts"] is want
