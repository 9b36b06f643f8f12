"""The Table 2 protocol script (experiments/tokenizer/table2.py) on small result files made for it: the plan,
the intervals, the paired verdicts and the README block it writes."""

import json
import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from experiments.tokenizer import table2  # noqa: E402

T975_DF5 = 2.5705818366147395  # two-sided 95 % t quantile, 5 degrees of freedom (scipy.stats.t.ppf(0.975, 5))


def record(row, world, seed, step, **metrics):
    base = {"mpjpe_local_mm": 30.0, "mpjpe_mm": 100.0, "mpjve_mm": 14.0, "root_height_error_mm": 30.0,
            "contact": 0.8, "penetration_scene_mean_mm": 20.0, "penetration_scene_max_mm": 300.0,
            "penetration_wall_mean_mm": 1.0, "wall_frames": 0.001}  # fmt: skip
    base.update(metrics)
    inter = {k: v for k, v in base.items() if k in table2.INTERACTION_METRICS}
    return {"row": row, "world_seed": world, "train_seed": seed, "step": step, "metrics": base,
            "breakdown": {"interaction": {"num_windows": 10, **inter}},
            "ground_truth": {"contact": 1.0, "penetration_scene_mean_mm": 15.0,
                             "penetration_scene_max_mm": 200.0}}  # fmt: skip


# Six pairs (2 worlds x 3 seeds). ours - A1 on root-relative MPJPE: -2, -3, -1, -2, -4, -0 -> mean -2, clearly
# below 0; on MPJVE: +0.5 +- noise around 0 (inconclusive); on contact: ours lower by 0.05 +- 0.01 (contradicted:
# the paper says higher).
PAIRS = [(1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (2, 2)]
D_MPJPE = [-2.0, -3.0, -1.0, -2.0, -4.0, 0.0]
D_MPJVE = [0.5, -0.5, 1.0, -1.0, 0.2, -0.1]
D_CONTACT = [-0.05, -0.04, -0.06, -0.05, -0.05, -0.05]


def make_results(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i, (w, s) in enumerate(PAIRS):
        a1 = record("A1", w, s, 3000, mpjpe_local_mm=30.0 + i)
        ours = record("full", w, s, 3000, mpjpe_local_mm=30.0 + i + D_MPJPE[i], mpjve_mm=14.0 + D_MPJVE[i],
                      contact=0.8 + D_CONTACT[i])  # fmt: skip
        for r in (a1, ours):
            table2.result_path(r["row"], w, s, 3000, folder).write_text(json.dumps(r))
    # one curve point at 1000 steps, one pair only
    for r in (record("A1", 1, 0, 1000, mpjpe_local_mm=40.0), record("full", 1, 0, 1000, mpjpe_local_mm=35.0)):
        table2.result_path(r["row"], 1, 0, 1000, folder).write_text(json.dumps(r))
    return folder


def expected(diffs):
    n = len(diffs)
    mean = sum(diffs) / n
    sd = math.sqrt(sum((d - mean) ** 2 for d in diffs) / (n - 1))
    return mean, T975_DF5 * sd / math.sqrt(n)


def test_interval_is_the_t_interval():
    mean, half, n = table2.interval(D_MPJPE)
    assert n == 6 and (mean, half) == pytest.approx(expected(D_MPJPE))
    assert table2.interval([3.0])[:2] == (3.0, pytest.approx(math.nan, nan_ok=True))
    assert table2.interval([]) == (pytest.approx(math.nan, nan_ok=True), pytest.approx(math.nan, nan_ok=True), 0)


def test_verdicts_are_computed_from_paired_differences(tmp_path):
    recs = table2.load_results(make_results(tmp_path / "res"))
    assert len(recs) == 14
    by = {c[4]: c for c in table2.CLAIMS if c[1:4] == ("full", "<", "A1") and c[5] == "all"}

    v = table2.verdict(recs, by["mpjpe_local_mm"], 3000)
    assert v["n"] == 6 and (v["diff"], v["half"]) == pytest.approx(expected(D_MPJPE))
    assert v["verdict"] == "reproduced"  # mean -2, half-width 1.48: the interval lies below 0
    assert table2.verdict(recs, by["mpjve_mm"], 3000)["verdict"] == "inconclusive"
    contact = next(c for c in table2.CLAIMS if c[1:5] == ("full", ">", "A1", "contact") and c[5] == "all")
    vc = table2.verdict(recs, contact, 3000)
    assert vc["verdict"] == "contradicted" and vc["diff"] == pytest.approx(-0.05)
    # the interaction windows are read from the breakdown (the same numbers here)
    inter = next(c for c in table2.CLAIMS if c[4] == "mpjpe_local_mm" and c[5] == "interaction")
    assert table2.verdict(recs, inter, 3000)["diff"] == pytest.approx(-2.0)
    # a claim about rows that were not run, and a step with a single pair
    a3 = next(c for c in table2.CLAIMS if c[1] == "A3")
    assert table2.verdict(recs, a3, 3000) == {"diff": pytest.approx(math.nan, nan_ok=True),
                                              "half": pytest.approx(math.nan, nan_ok=True), "n": 0,
                                              "verdict": "not measured"}  # fmt: skip
    assert table2.verdict(recs, by["mpjpe_local_mm"], 1000)["verdict"] == "inconclusive (one pair)"


def test_render_and_readme_block(tmp_path):
    recs = table2.load_results(make_results(tmp_path / "res"))
    text = table2.render(recs, 3000)
    mean, half = expected([30.0 + i for i in range(6)])
    assert f"| A1: scene-agnostic | 6 | {mean:.1f} ± {half:.1f} |" in text  # the A1 row's first cell
    assert "| ground truth (metric floor) |" in text
    d, h = expected(D_MPJPE)
    assert f"| 3000 | 6 | {d:.1f} ± {h:.1f} |" in text  # the curve's row at 3000 steps
    assert "| 1000 | 1 | -5.0 |" in text
    lines = [ln for ln in text.splitlines() if ln.startswith("| Adding scene geometry ... reducing MPJPE")]
    assert len(lines) == 1 and lines[0].endswith("| 6 | reproduced |")
    assert text.count("| not measured |") == sum(1 for c in table2.CLAIMS if {"A2a", "A2b", "A3", "A4a", "A4b"}
                                                   & {c[1], c[3]})  # fmt: skip

    readme = tmp_path / "README.md"
    readme.write_text("intro\n<!-- table2:start -->\nold\n<!-- table2:end -->\ntail\n")
    table2.write_readme(text, readme)
    body = readme.read_text()
    assert body.startswith("intro\n<!-- table2:start -->\n| ") or body.startswith("intro\n<!-- table2:start -->\nMean")
    assert "old" not in body and body.endswith("<!-- table2:end -->\ntail\n") and text in body
    readme.write_text("no markers")
    with pytest.raises(SystemExit, match="markers"):
        table2.write_readme(text, readme)


def test_a_broken_result_file_is_named(tmp_path):
    folder = make_results(tmp_path / "res")
    (folder / "full-w9-s0-k3000.json").write_text('{"row": "full"}')
    with pytest.raises(SystemExit, match=r"full-w9-s0-k3000.json: not a table2 result record"):
        table2.load_results(folder)


def test_plan_trains_ours_and_a1_first_and_every_row_on_every_world_and_seed():
    runs = table2.plan()
    head = runs[:12]
    assert {r[0] for r in head} == {"full", "A1"} and all(r[3] == (1000, 3000) for r in head)
    assert {(r[1], r[2]) for r in head} == {(w, s) for w in table2.WORLDS for s in table2.SEEDS}
    assert [r for r in runs if 10000 in r[3]] == [(row, w, 0, (10000,)) for row in ("full", "A1") for w in (1, 2)]
    for row in table2.ROW_FILES:
        pairs = {(r[1], r[2]) for r in runs if r[0] == row and table2.TABLE_STEPS in r[3]}
        assert pairs == {(w, s) for w in table2.WORLDS for s in table2.SEEDS}, row
        assert (ROOT / "experiments" / "tokenizer" / table2.ROW_FILES[row]).exists()
