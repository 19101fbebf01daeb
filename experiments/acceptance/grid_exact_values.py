"""Exact values of the Garden and Bridge fixed policies at the paper's risk levels,
and where each objective's best fixed policy changes. Prints markdown.

    .venv/bin/python experiments/acceptance/grid_exact_values.py
"""

import numpy as np

from rewardrisk.errors import quiet_coherence
from rewardrisk.evaluation.optimum import exact_policy_atoms, exact_policy_values
from rewardrisk.evaluation.tabular import exact_measures

LEVELS = {"garden": {"lam": 0.55, "alpha": 0.6, "beta": 1.0}, "bridge": {"lam": 0.5, "alpha": 0.6, "beta": 1.0}}
SWEEPS = {
    "lam": ("rmad-ppo", np.round(np.arange(0, 4.0001, 0.01), 2)),
    "alpha": ("rcvar-ppo", np.round(np.arange(0.001, 1.0001, 0.001), 3)),
    "beta": ("trvo", np.round(np.arange(0, 5.0001, 0.01), 2)),
}


def switches(env, algo, grid):
    names, values = exact_policy_values(env, algo, grid)  # [L, P]
    best = ["=".join(n for n, x in zip(names, row) if x >= row.max() - 1e-12) for row in values]
    return ", ".join(f"{grid[i]:g}: {best[i]}" for i in range(len(grid)) if i == 0 or best[i] != best[i - 1])


def main():
    for env, lv in LEVELS.items():
        atoms = exact_policy_atoms(env)
        print(f"\n### {env} (lam {lv['lam']}, alpha {lv['alpha']}, beta {lv['beta']})\n")
        print("| policy | J | RMAD | volatility | P(reward = -1) | Mean-RMAD | RCVaR | Mean-Volatility |")
        print("|---|---|---|---|---|---|---|---|")
        with quiet_coherence():
            for name, (r, w) in atoms.items():
                ms = exact_measures(r, w, lam=lv["lam"], alphas=(lv["alpha"],), beta=lv["beta"])
                print(
                    f"| {name} | {ms['J']:.4f} | {ms['rmad']:.4f} | {ms['volatility']:.4f} | "
                    f"{w[r == -1].sum():.4f} | {ms['mean_rmad']:.4f} | "
                    f"{ms['rcvar'][format(lv['alpha'], 'g')]:.4f} | {ms['mean_volatility']:.4f} |"
                )
        print()
        for name, (algo, grid) in SWEEPS.items():
            print(f"- best fixed policy as {name} grows: {switches(env, algo, grid)}")


if __name__ == "__main__":
    main()
