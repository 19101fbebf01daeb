"""Draw the figures shown in docs/figures.md from quick sweeps, at a small size.

    rewardrisk reproduce bandit --quick               # results/bandit-quick
    rewardrisk reproduce noisy-point-reacher --quick  # results/noisy-point-reacher-quick
    rewardrisk reproduce bridge --quick               # results/bridge-quick
    .venv/bin/python scripts/docs_figures.py results

writes docs/figures/<sweep>-<figure>.png (72 dpi, 96 colours; the sweeps' own figures are 110 dpi, with PDFs).
"""

import io
import sys
from pathlib import Path

from PIL import Image

from rewardrisk.experiments import figures
from rewardrisk.experiments.store import ResultsStore

SHOWN = {
    "bandit-quick": ("comparison", "frontier", "optimal-action", "criteria", "histograms"),
    "noisy-point-reacher-quick": ("comparison", "optimal-action"),
    "bridge-quick": ("comparison", "criteria", "layout", "learning-curves"),
}
OUT = Path(__file__).resolve().parents[1] / "docs" / "figures"


def main(results: Path) -> None:
    OUT.mkdir(exist_ok=True)
    for sweep, kinds in SHOWN.items():
        store = ResultsStore(results / sweep)
        for kind in kinds:
            spec = figures.FIGURES[kind]
            fig = spec.drawing()(store.env if spec.of_env else store)
            buffer = io.BytesIO()
            fig.savefig(buffer, format="png", dpi=72, bbox_inches="tight")
            path = OUT / f"{sweep.removesuffix('-quick')}-{kind}.png"
            Image.open(buffer).convert("RGB").quantize(colors=96).save(path, optimize=True)  # a third of the bytes
            print(path, f"{path.stat().st_size // 1024} KiB")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "results"))
