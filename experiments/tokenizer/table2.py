"""Table 2 with confidence: every tokenizer row over several training seeds and world seeds, intervals, verdicts.

    python experiments/tokenizer/table2.py run   [--out runs/table2] [--jobs 2]   # worlds, training, evaluation
    python experiments/tokenizer/table2.py table [--readme]                     # from the committed result files

The protocol (``PLAN``): each row of the paper's Table 2 that concerns the tokenizer is trained at ``:cpu``
size (``experiments/tokenizer/<row>.py:cpu``) with training seeds ``SEEDS`` (initialisation and data order)
on each of the worlds ``WORLDS`` (``scemos data synth --scenes 24 --sequences-per-scene 4 --seed W``: seeds
nobody tuned on), and evaluated on that world's test split (unseen rooms) at each step of ``CURVE_STEPS``
(the training-length curve, ours and A1 only) or of ``TABLE_STEPS`` (every row). Every run keeps a checkpoint
every 1,000 steps, so a longer run gives the shorter points of the curve too. ``run`` is resumable at every
level: a world that exists, a run that reached its steps and a result file that exists are skipped, and an
interrupted training resumes from its last checkpoint (SIGTERM saves one). ``--jobs N`` trains N runs at a time,
each pinned to its own core (on 2 cores, two single-core runs give ~1.3x the throughput of one two-core run).

Each evaluation is copied to ``experiments/tokenizer/results/table2/<row>-w<world>-s<seed>-k<steps>.json``
(small; committed). ``table`` reads only those files and prints (``--readme``: also writes between the markers of
experiments/tokenizer/README.md) the table of means with 95 % confidence intervals, the curve, and one verdict
per claim of the paper's Table 2 text (``CLAIMS``), computed from paired differences (same world, same seed):
*reproduced* when the interval of the difference lies on the paper's side of zero, *contradicted* when it lies
on the other side, *inconclusive* otherwise (t interval over the pairs; no correction for the number of claims).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from scemos_jax import fileio  # noqa: E402

RESULTS = ROOT / "experiments" / "tokenizer" / "results" / "table2"
README = ROOT / "experiments" / "tokenizer" / "README.md"
ROW_FILES = {"full": "ours.py", "A1": "a1_no_scene.py", "A2a": "a2a_grid16.py", "A2b": "a2b_grid64.py",
             "A3": "a3_voxels.py", "A4a": "a4a_film.py", "A4b": "a4b_xattn.py"}  # fmt: skip
WORLDS = (1, 2)
SEEDS = (0, 1, 2)
CURVE_STEPS = (1000, 3000, 10000)
TABLE_STEPS = 3000
CKPT_EVERY = 1000


Run = tuple[str, int, int, tuple[int, ...]]  # (row, world seed, training seed, steps to evaluate)


def plan(worlds=WORLDS, seeds=SEEDS, curve_steps=CURVE_STEPS, table_steps=TABLE_STEPS, rows=tuple(ROW_FILES),
         curve_rows=("full", "A1"), long_runs=((1, 0), (2, 0))) -> list[Run]:  # fmt: skip
    """The runs in the order they are trained: ``(row, world, seed, steps to evaluate)``.

    First ours and A1 on every world and seed up to the table's length (with the shorter curve points), then
    the curve's longer points for the ``(world, seed)`` pairs of ``long_runs``, then the other rows, seed by
    seed and world by world, so that a run stopped early leaves every row with the same pairs."""
    short = tuple(s for s in curve_steps if s <= table_steps)
    longer = tuple(s for s in curve_steps if s > table_steps)
    first = [(r, w, s, short) for r in curve_rows for w in worlds for s in seeds]
    if table_steps not in short:
        first = [(r, w, s, (*short, table_steps)) for r, w, s, _ in first]
    out = list(first)
    if longer:
        out += [(r, w, s, longer) for r in curve_rows for w, s in long_runs]
    out += [(r, w, s, (table_steps,)) for s in seeds for w in worlds for r in rows if r not in curve_rows]
    return out


def result_path(row: str, world: int, seed: int, steps: int, results: Path = RESULTS) -> Path:
    return results / f"{row}-w{world}-s{seed}-k{steps}.json"


# ---------------------------------------------------------------------------------------------------- running


def _scemos(*args: str, core: int | None = None, log: Path | None = None) -> None:
    cmd = [sys.executable, "-m", "scemos_jax.cli", *args]
    pre = None
    if core is not None and hasattr(os, "sched_setaffinity"):

        def pre():
            os.sched_setaffinity(0, {core})
            os.nice(5)

    out = open(log, "a") if log else None
    try:
        subprocess.run(cmd, check=True, preexec_fn=pre, stdout=out, stderr=subprocess.STDOUT if out else None)
    finally:
        if out:
            out.close()


def world_dir(out: Path, world: int) -> Path:
    return out / f"world{world}"


def ensure_world(out: Path, world: int) -> Path:
    d = world_dir(out, world)
    if not (d / "dataset.json").exists():
        print(f"[table2] building world {world} -> {d}", flush=True)
        _scemos("data", "synth", "--out", str(d), "--scenes", "24", "--sequences-per-scene", "4",
                "--seed", str(world), "--overwrite")  # fmt: skip
    return d


def _checkpoint_steps(workdir: Path) -> set[int]:
    d = workdir / "checkpoints"
    return {int(p.name) for p in d.iterdir() if p.name.isdigit()} if d.is_dir() else set()


def run_dir(out: Path, row: str, world: int, seed: int) -> Path:
    return out / "runs" / f"{row}-w{world}-s{seed}"


def _trained_elsewhere() -> set[str]:
    """The workdirs some live process is training now (``scemos_jax.cli train ... --workdir DIR``; read from
    /proc, empty where there is none): another driver's runs, which this one must not train again."""
    found = set()
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            args = cmdline.read_bytes().split(b"\0")
        except OSError:
            continue
        if b"scemos_jax.cli" in args and b"train" in args and b"--workdir" in args:
            i = args.index(b"--workdir")
            if i + 1 < len(args):
                found.add(str(Path(args[i + 1].decode()).resolve()))
    return found


def run_one(out: Path, row: str, world: int, seed: int, steps: tuple[int, ...], core: int | None,
            train_only: bool) -> None:  # fmt: skip
    workdir = run_dir(out, row, world, seed)
    log = out / "logs" / f"{row}-w{world}-s{seed}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    todo = [k for k in steps if not result_path(row, world, seed, k).exists()]
    if not todo:
        return
    target = max(steps)
    if target not in _checkpoint_steps(workdir):
        t0 = time.perf_counter()
        print(f"[table2] train {row} world {world} seed {seed} -> {target} steps", flush=True)
        _scemos("train", "tokenizer", "--config", f"{ROOT / 'experiments/tokenizer' / ROW_FILES[row]}:cpu",
                "--workdir", str(workdir), f"--config.data.path={world_dir(out, world)}",
                f"--config.train.seed={seed}", f"--config.train.steps={target}",
                f"--config.train.ckpt_every={CKPT_EVERY}", "--config.train.keep_checkpoints=100",
                "--no-progress", core=core, log=log)  # fmt: skip
        print(f"[table2] trained {row} world {world} seed {seed} ({time.perf_counter() - t0:.0f} s)", flush=True)
    if train_only:
        return
    for k in todo:
        dest = result_path(row, world, seed, k)
        dest.parent.mkdir(parents=True, exist_ok=True)
        _scemos("eval", "tokenizer", "--workdir", str(workdir), "--split", "test", "--step", str(k),
                "--out", str(dest), "--no-progress", core=core, log=log)  # fmt: skip
        rec = json.loads(dest.read_text())
        rec.update({"row": row, "world_seed": world, "train_seed": seed})
        for key in ("workdir", "dataset"):
            rec.pop(key, None)
        fileio.write_json(dest, rec)
        print(f"[table2] evaluated {row} world {world} seed {seed} at {k}", flush=True)


def run_all(out: Path, jobs: int, train_only: bool, runs=None) -> None:
    runs = plan() if runs is None else runs
    for w in sorted({w for _, w, _, _ in runs}):
        ensure_world(out, w)
    cores = os.cpu_count() or 1
    errors = []

    def work(i_job, core):
        _, job = i_job
        try:
            run_one(out, *job, core=core, train_only=train_only)
        except subprocess.CalledProcessError as e:  # go on with the others; a rerun retries it
            errors.append((job, e))
            print(f"[table2] FAILED {job}: {e} (log in {out / 'logs'})", flush=True)

    pending, busy, lock = list(enumerate(runs)), set(), threading.Lock()

    def lane(core):
        while True:
            with lock:  # the next job whose run folder no other lane, and no other process, is training
                elsewhere = _trained_elsewhere()
                free = [ij for ij in pending if ij[1][:3] not in busy
                        and str(run_dir(out, *ij[1][:3]).resolve()) not in elsewhere]  # fmt: skip
                if not pending:
                    return
                if free:
                    pending.remove(free[0])
                    busy.add(free[0][1][:3])
            if not free:
                time.sleep(5)
                continue
            work(free[0], core)
            with lock:
                busy.discard(free[0][1][:3])

    with ThreadPoolExecutor(jobs) as pool:
        list(pool.map(lane, [c % cores if jobs > 1 else None for c in range(jobs)]))
    if errors:
        raise SystemExit(f"[table2] {len(errors)} run(s) failed; rerun the same command to retry them")


# ---------------------------------------------------------------------------------------------------- the table

# (key, column label, format, True when higher is better); "all" windows, and the interaction windows' subset.
METRICS = (
    ("mpjpe_local_mm", "MPJPE root-rel. (mm)", ".1f", False),
    ("mpjpe_mm", "MPJPE global (mm)", ".1f", False),
    ("mpjve_mm", "MPJVE (mm/frame)", ".2f", False),
    ("root_height_error_mm", "root height err. (mm)", ".1f", False),
    ("contact", "contact", ".3f", True),
    ("penetration_scene_mean_mm", "pen. floor+furn. mean (mm)", ".1f", False),
    ("penetration_scene_max_mm", "pen. floor+furn. max (mm)", ".0f", False),
    ("penetration_wall_mean_mm", "pen. walls mean (mm)", ".1f", False),
    ("wall_frames", "frames in walls", ".4f", False),
)
INTERACTION_METRICS = ("mpjpe_local_mm", "mpjpe_mm", "root_height_error_mm", "contact", "penetration_scene_mean_mm")
ROW_LABELS = {"full": "ours", "A1": "A1: scene-agnostic", "A2a": "A2a: heightmap 16x16", "A2b": "A2b: heightmap 64x64",
              "A3": "A3: voxel occupancy", "A4a": "A4a: FiLM", "A4b": "A4b: cross-attention"}  # fmt: skip

# The claims of the paper's Table 2 text (Sec. 4, "Tokenizer ablations"), each as "row_x <relation> row_y on a
# metric": the relation is what the paper says (and its table shows). MPJPE is the root-relative one (the
# convention the paper's 22 mm implies: MoMask-style evaluations subtract each frame's pelvis); penetration is the
# floor's and furniture's, the walls apart.
CLAIMS = (
    ("Adding scene geometry ... reducing MPJPE", "full", "<", "A1", "mpjpe_local_mm", "all"),
    ("... and MPJVE", "full", "<", "A1", "mpjve_mm", "all"),
    ("... while raising contact", "full", ">", "A1", "contact", "all"),
    ("... and lowering mean penetration", "full", "<", "A1", "penetration_scene_mean_mm", "all"),
    ("... and max penetration", "full", "<", "A1", "penetration_scene_max_mm", "all"),
    ("(the same, MPJPE global: the root path included)", "full", "<", "A1", "mpjpe_mm", "all"),
    ("(the same, root height)", "full", "<", "A1", "root_height_error_mm", "all"),
    ("(the same, interaction windows) MPJPE", "full", "<", "A1", "mpjpe_local_mm", "interaction"),
    ("(the same, interaction windows) root height", "full", "<", "A1", "root_height_error_mm", "interaction"),
    ("(the same, interaction windows) contact", "full", ">", "A1", "contact", "interaction"),
    ("(the same, interaction windows) penetration", "full", "<", "A1", "penetration_scene_mean_mm", "interaction"),
    ("A2: 32x32 is the best trade-off; coarser maps lose detail (MPJVE)", "full", "<", "A2a", "mpjve_mm", "all"),
    ("... coarser maps (penetration)", "full", "<", "A2a", "penetration_scene_mean_mm", "all"),
    ("... denser ones add redundant noise (MPJVE)", "full", "<", "A2b", "mpjve_mm", "all"),
    ("... denser ones (penetration)", "full", "<", "A2b", "penetration_scene_mean_mm", "all"),
    ("A3: a voxel grid slightly improves MPJPE", "A3", "<", "full", "mpjpe_local_mm", "all"),
    ("... but worsens MPJVE", "A3", ">", "full", "mpjve_mm", "all"),
    ("... and penetration", "A3", ">", "full", "penetration_scene_mean_mm", "all"),
    ("A4: concatenation outperforms FiLM (MPJPE)", "full", "<", "A4a", "mpjpe_local_mm", "all"),
    ("... and cross-attention (MPJPE)", "full", "<", "A4b", "mpjpe_local_mm", "all"),
    ("... which increase penetration (FiLM)", "A4a", ">", "full", "penetration_scene_mean_mm", "all"),
    ("... (cross-attention)", "A4b", ">", "full", "penetration_scene_mean_mm", "all"),
)


def load_results(results: Path = RESULTS) -> list[dict]:
    """Every result file of ``results`` (sorted by name); a file that is not a result record is an error."""
    out = []
    for p in sorted(results.glob("*.json")):
        try:
            rec = json.loads(p.read_text())
            _ = rec["row"], rec["world_seed"], rec["train_seed"], rec["step"], rec["metrics"]
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise SystemExit(f"{p}: not a table2 result record ({type(e).__name__}: {e})") from None
        out.append(rec)
    return out


def value(rec: dict, key: str, group: str = "all") -> float | None:
    src = rec["metrics"] if group == "all" else (rec.get("breakdown") or {}).get(group) or {}
    v = src.get(key)
    return None if v is None else float(v)


def interval(xs) -> tuple[float, float, int]:
    """Mean and half-width of the two-sided 95 % t interval of ``xs``, and n (half-width nan when n < 2)."""
    from scipy import stats

    xs = [float(x) for x in xs]
    n = len(xs)
    if n == 0:
        return math.nan, math.nan, 0
    mean = sum(xs) / n
    if n < 2:
        return mean, math.nan, 1
    sd = math.sqrt(sum((x - mean) ** 2 for x in xs) / (n - 1))
    return mean, float(stats.t.ppf(0.975, n - 1)) * sd / math.sqrt(n), n


def select(records, row: str, step: int) -> dict[tuple[int, int], dict]:
    """``{(world, seed): record}`` of ``row`` at ``step``."""
    return {(r["world_seed"], r["train_seed"]): r for r in records if r["row"] == row and r["step"] == step}


def verdict(records, claim, step: int) -> dict:
    """The paired difference x - y (same world and seed) of a claim at ``step``, its interval and the verdict."""
    _, x, rel, y, key, group = claim
    a, b = select(records, x, step), select(records, y, step)
    pairs = [(value(a[k], key, group), value(b[k], key, group)) for k in sorted(set(a) & set(b))]
    diffs = [u - v for u, v in pairs if u is not None and v is not None]
    mean, half, n = interval(diffs)
    if n < 2:
        word = "not measured" if n == 0 else "inconclusive (one pair)"
    else:
        lo, hi = mean - half, mean + half
        paper_side = hi < 0 if rel == "<" else lo > 0
        other_side = lo > 0 if rel == "<" else hi < 0
        word = "reproduced" if paper_side else "contradicted" if other_side else "inconclusive"
    return {"diff": mean, "half": half, "n": n, "verdict": word}


def _cell(mean, half, fmt) -> str:
    if math.isnan(mean):
        return ""
    return f"{mean:{fmt}}" if math.isnan(half) else f"{mean:{fmt}} ± {half:{fmt}}"


def _fmt(key: str) -> str:
    return next(f for k, _, f, _ in METRICS if k == key)


def _label(key: str) -> str:
    return next(lab for k, lab, _, _ in METRICS if k == key)


def render(records, step: int = TABLE_STEPS) -> str:
    """The markdown of the table at ``step``, the interaction table, the curve (ours vs A1) and the verdicts."""
    rows = [r for r in ROW_FILES if select(records, r, step)]
    lines = [f"Mean ± half-width of the 95 % t interval over the runs (n: worlds x training seeds), {step} steps, "
             "test splits (unseen rooms).", ""]  # fmt: skip
    head = "| Variant | n | " + " | ".join(lab for _, lab, _, _ in METRICS) + " |"
    lines += [head, "|---|---|" + "---|" * len(METRICS)]
    for row in rows:
        recs = list(select(records, row, step).values())
        cells = [_cell(*interval([value(r, k) for r in recs if value(r, k) is not None])[:2], f)
                 for k, _, f, _ in METRICS]  # fmt: skip
        lines.append(f"| {ROW_LABELS[row]} | {len(recs)} | " + " | ".join(cells) + " |")
    gts = [r.get("ground_truth") or {} for r in records if r["step"] == step and r["row"] == rows[0]] if rows else []
    if gts and all("penetration_scene_mean_mm" in g for g in gts):
        measured = ("contact", "penetration_scene_mean_mm", "penetration_scene_max_mm")  # the data's own
        cells = [_cell(*interval([g[k] for g in gts])[:2], f) if k in measured else "0" if "mpj" in k
                 or "error" in k else "" for k, _, f, _ in METRICS]  # fmt: skip
        lines.append("| ground truth (metric floor) | | " + " | ".join(cells) + " |")

    lines += ["", f"Interaction windows only (sitting down, seated, standing up, stepping), {step} steps:", ""]
    lines += ["| Variant | n | " + " | ".join(_label(k) for k in INTERACTION_METRICS) + " |",
              "|---|---|" + "---|" * len(INTERACTION_METRICS)]  # fmt: skip
    for row in rows:
        recs = list(select(records, row, step).values())
        cells = [_cell(*interval([value(r, k, "interaction") for r in recs
                                  if value(r, k, "interaction") is not None])[:2], _fmt(k))
                 for k in INTERACTION_METRICS]  # fmt: skip
        lines.append(f"| {ROW_LABELS[row]} | {len(recs)} | " + " | ".join(cells) + " |")

    steps = sorted({r["step"] for r in records if r["row"] in ("full", "A1")})
    curve_keys = ("mpjpe_local_mm", "mpjpe_mm", "mpjve_mm", "contact", "penetration_scene_mean_mm")
    lines += ["", "Training length: ours - A1, paired by world and seed (negative: ours lower), mean ± 95 % "
              "interval, and ours / A1 alone:", ""]  # fmt: skip
    lines += ["| steps | pairs | " + " | ".join(f"{_label(k)}: ours - A1" for k in curve_keys) + " | "
              + " | ".join(f"{_label(k)}: ours / A1" for k in curve_keys[:1]) + " |",
              "|---|---|" + "---|" * (len(curve_keys) + 1)]  # fmt: skip
    for k_step in steps:
        cells, n = [], 0
        for key in curve_keys:
            v = verdict(records, ("", "full", "<", "A1", key, "all"), k_step)
            cells.append(_cell(v["diff"], v["half"], _fmt(key)))
            n = max(n, v["n"])
        alone = [_cell(*interval([value(r, "mpjpe_local_mm") for r in select(records, row, k_step).values()])[:2],
                       ".1f") for row in ("full", "A1")]  # fmt: skip
        lines.append(f"| {k_step} | {n} | " + " | ".join(cells) + f" | {alone[0]} / {alone[1]} |")

    lines += ["", f"Verdicts at {step} steps (paired x - y; *reproduced*: the interval lies on the paper's side of "
              "0, *contradicted*: on the other side):", "",
              "| Claim (paper) | x | relation | y | metric | x - y | pairs | verdict |",
              "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for claim in CLAIMS:
        text, x, rel, y, key, group = claim
        v = verdict(records, claim, step)
        metric = _label(key) + ("" if group == "all" else f", {group}")
        lines.append(f"| {text} | {ROW_LABELS[x]} | {rel} | {ROW_LABELS[y]} | {metric} | "
                     f"{_cell(v['diff'], v['half'], _fmt(key))} | {v['n']} | {v['verdict']} |")  # fmt: skip
    return "\n".join(lines)


def write_readme(text: str, readme: Path = README, block: str = "table2") -> None:
    """Replaces what stands between ``<!-- BLOCK:start -->`` and ``<!-- BLOCK:end -->`` in ``readme`` (atomically)."""
    start, end = f"<!-- {block}:start -->", f"<!-- {block}:end -->"
    body = readme.read_text()
    if start not in body or end not in body:
        raise SystemExit(f"{readme}: the markers {start} / {end} are missing")
    head, rest = body.split(start, 1)
    fileio.write_bytes(readme, f"{head}{start}\n{text}\n{end}{rest.split(end, 1)[1]}".encode())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="build the worlds, train and evaluate every run of the plan (resumable)")
    r.add_argument("--out", type=Path, default=ROOT / "runs" / "table2")
    r.add_argument("--jobs", type=int, default=2)
    r.add_argument("--train-only", action="store_true", help="train, evaluate later")
    t = sub.add_parser("table", help="the tables and verdicts from the committed result files")
    t.add_argument("--readme", action="store_true")
    t.add_argument("--results", type=Path, default=RESULTS)
    t.add_argument("--step", type=int, default=TABLE_STEPS, help="the training length of the table")
    args = ap.parse_args(argv)
    if args.cmd == "run":
        t0 = time.perf_counter()
        run_all(args.out.resolve(), args.jobs, args.train_only)
        print(f"[table2] done in {time.perf_counter() - t0:.0f} s", flush=True)
        return 0
    records = load_results(args.results)
    if not records:
        raise SystemExit(f"{args.results}: no result files yet (run `table2.py run` first)")
    text = render(records, args.step)
    print(text)
    if args.readme:
        write_readme(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
