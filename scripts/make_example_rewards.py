"""Regenerate src/rewardrisk/data/example_rewards.csv (the `make run` example).

Point-Reacher-like per-step rewards of a noisy policy: 40 episodes of 10 steps.
"""

from pathlib import Path

import numpy as np
import pandas as pd

rng = np.random.default_rng(2026)
rows = []
for episode in range(40):
    s = rng.uniform(5.0, 5.1) * rng.choice([-1.0, 1.0])
    for step in range(10):
        a = np.clip(-np.sign(s) * 1.2 + rng.normal(0, 0.3), -2, 2)
        s = np.clip(rng.normal(s + a, np.sqrt(a * a + 0.01)), -10, 10)
        reward = -(0.1 * abs(s) + max(abs(a) - 1.0, 0.0) ** 2)
        rows.append((episode, step, round(float(reward), 6)))
out = Path(__file__).resolve().parents[1] / "src/rewardrisk/data/example_rewards.csv"
pd.DataFrame(rows, columns=["episode", "step", "reward"]).to_csv(out, index=False)
print(f"wrote {out}")
