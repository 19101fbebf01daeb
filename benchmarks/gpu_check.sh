#!/usr/bin/env bash
# The robots in JAX on an NVIDIA GPU, in one short script (about 8 minutes): hopper-brax and
# walker-brax at their paper settings, 25 runs (5 levels x 5 seeds) of RMAD-PPO vmapped on the GPU.
# It prints a Markdown table for docs/benchmarks.md.
#
#     bash benchmarks/gpu_check.sh            # from the repository root, on a machine with a GPU
#
# Needs the `gpu` extra (installed here if missing, from constraints.txt). Measured per robot:
#   - compile seconds of the algorithm group's program (first call minus a steady one),
#   - env steps/s of the group in steady state (median of 3),
#   - an algorithm group's wall time at 1/100 of the paper's budget (Hopper 120k, Walker 480k
#     steps a run), end to end through `training.train` (compile included), and projected to
#     the whole budget from the steady rate.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
test -x "$PY" || make .venv/.installed
"$PY" -c 'import jax_cuda12_plugin' 2>/dev/null || "$PY" -m pip install -q -c constraints.txt -e '.[gpu]'
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
cd benchmarks
exec timeout 480 ../"$PY" - <<'EOF'
import statistics
import time

import jax

from common import prepare
from rewardrisk.training import paper_config, train

assert jax.default_backend() == "gpu", f"JAX runs on {jax.default_backend()}, not a GPU (the gpu extra?)"
device = jax.devices()[0].device_kind
rows = []
for env, paper_steps in (("hopper-brax", 12_000_000), ("walker-brax", 48_000_000)):
    run, steps, compile_s = prepare(env, "rmad-ppo", 25, 1, 1)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    rate = steps / statistics.median(times)
    budget = paper_steps // 100
    config = paper_config(env, "rmad-ppo", total_steps=budget)
    t0 = time.perf_counter()
    train(config, [0.0, 0.2, 0.37, 0.45, 0.5], range(5), progress=False)
    group_s = time.perf_counter() - t0
    projected_h = 25 * paper_steps / rate / 3600
    rows.append((env, f"{rate:,.0f}", f"{compile_s:.0f}", f"{group_s:.0f}", f"{projected_h:.2f}"))
    print(rows[-1], flush=True)
print()
print(f"GPU: {device}, JAX {jax.__version__}")
print("| robot | 25 runs, env steps/s | compile s | a group at 1/100 of the budget, s | a group's whole budget, h |")
print("|---|---|---|---|---|")
for row in rows:
    print("| " + " | ".join(row) + " |")
EOF
