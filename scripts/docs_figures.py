"""Draw the figures shown in docs/figures.md from quick sweeps, at a small size.

    rewardrisk reproduce bandit --quick               # results/bandit-quick
    rewardrisk reproduce noisy-point-reacher --quick  # results/noisy-point-reacher-quick
    rewardrisk reproduce bridge --quick               # results/bridge-quick
    rewardrisk reproduce hopper-brax-gait             # results/hopper-brax-gait (the paper's budget: an hour)
    .venv/bin/python scripts/docs_figures.py results [SWEEP ...]

writes docs/figures/<sweep>-<figure>.png (72 dpi, 96 colours; the sweeps' own figures are 110 dpi, with PDFs),
for every sweep of SHOWN or only those named.
"""

import io
import sys
from pathlib import Path

from PIL import Image

from rewardrisk.experiments.figures.render import figure
from rewardrisk.experiments.store import ResultsStore

SHOWN = {
    "bandit-quick": ("comparison", "frontier", "optimal-action", "criteria", "histograms"),
    "noisy-point-reacher-quick": ("comparison", "optimal-action"),
    "bridge-quick": ("comparison", "criteria", "layout", "learning-curves"),
    "hopper-brax-gait": ("gait",),  # Figures 9-10
}
OUT = Path(__file__).resolve().parents[1] / "docs" / "figures"


def main(results: Path, only: list[str]) -> None:
    OUT.mkdir(exist_ok=True)
    for sweep, kinds in SHOWN.items():
        if only and sweep not in only:
            continue
        store = ResultsStore(results / sweep)
        for kind in kinds:
            _, fig = figure(kind, store)
            buffer = io.BytesIO()
            fig.savefig(buffer, format="png", dpi=72, bbox_inches="tight")
            name = sweep.removesuffix("-quick")
            path = OUT / (f"{name}.png" if name.endswith(kind) else f"{name}-{kind}.png")
            Image.open(buffer).convert("RGB").quantize(colors=96).save(path, optimize=True)  # a third of the bytes
            print(path, f"{path.stat().st_size // 1024} KiB")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "results"), sys.argv[2:])
