"""What the notebooks share: their output folder, the repository root, inline display, and the tiny world.

Imported as ``from nbutil import ...``: a notebook run as a script has its own folder on ``sys.path``, and
Jupyter runs it with that folder as the working directory.
"""

from __future__ import annotations

import os
from pathlib import Path


def output_dir(name: str) -> Path:
    """``$SCEMOS_NOTEBOOK_OUT``, else ``notebook_out/<name>`` under the current folder (created)."""
    out = Path(os.environ.get("SCEMOS_NOTEBOOK_OUT") or Path.cwd() / "notebook_out" / name)
    out.mkdir(parents=True, exist_ok=True)
    return out


def repo_root() -> Path:
    """The repository (the folder holding ``experiments/``): beside this file, else from the installed package
    (an editable install) or the current folder and its parents."""
    import scemos_jax

    here = Path(__file__).resolve().parents[1]
    for root in [here, Path(scemos_jax.__file__).resolve().parents[1], Path.cwd(), *Path.cwd().parents]:
        if (root / "experiments" / "tokenizer" / "ours.py").is_file():
            return root
    raise FileNotFoundError("experiments/ not found: run this from the scemos_jax checkout")


def under_ipython() -> bool:
    try:
        from IPython import get_ipython
    except ImportError:
        return False
    return get_ipython() is not None


def show(img, path: Path) -> Path:
    """Saves the PIL image ``img`` as ``path`` and displays it when running under IPython."""
    img.save(path)
    if under_ipython():
        from IPython.display import display

        display(img)
    print(f"wrote {path}")
    return path


def tiny_world(out: Path):
    """The notebooks' world (3 rooms x 1 sequence of 8-10 s) in ``out/world``: loaded when it is there."""
    from scemos_jax.data.format import DatasetError, load_dataset
    from scemos_jax.synth.world import WorldConfig, build_world

    try:
        return load_dataset(out / "world")
    except DatasetError:
        return build_world(out / "world", WorldConfig(num_scenes=3, sequences_per_scene=1, seconds=(8, 10)), seed=0,
                           overwrite=True, progress=False)  # fmt: skip
