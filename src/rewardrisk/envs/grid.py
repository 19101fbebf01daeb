"""Garden and Bridge grid-worlds (docs/math.md §5): tabular MDPs drawn in ASCII.

Legend: `S` start, `G` goal (absorbing, 2.5 per step), `#` grass / `~` ravine
(absorbing, -1 per step: the lowest reward), `.` ground, `=` short bridge
(slippery), `-` long bridge (ordinary ground, named for the drawing).
A move of speed k goes k cells one at a time, stopping at the border and in
an absorbing cell. It goes the intended way with probability p, else in one of
the three other directions, uniformly. Entering or staying in an absorbing
cell pays that cell's reward; any other step pays
`progress * (D_prev - D) + 0.2`, D the Manhattan distance to the goal.
Absorbing cells hold the agent until the horizon (no early termination), so
the occupancy measure (docs/math.md §1) needs no tail. With
`absorbing_termination=True` the episode ends instead on entering an absorbing
cell, and the cell's reward is paid as the analytic tail until the horizon: the
same occupancy distribution of the reward, with the tail counted exactly
rather than simulated.

Everything is a table: P[s, a, s'] and R[s, a, s'], built once in numpy. The
JAX env samples s' from P; `rewardrisk.evaluation.tabular` evaluates any fixed policy
exactly from the same tables.
"""

from __future__ import annotations

import dataclasses
from collections import deque

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.envs.base import Discrete, FunctionalEnv, TabularModel, time_remaining

DIRECTIONS = {"up": (-1, 0), "right": (0, 1), "down": (1, 0), "left": (0, -1)}
ABSORBING = {"G": 2.5, "#": -1.0, "~": -1.0}
CELL_NAMES = {
    "S": "start",
    "G": "goal (absorbing, +2.5 a step)",
    "#": "grass (absorbing, -1 a step)",
    "~": "ravine (absorbing, -1 a step)",
    ".": "ground",
    "=": "short bridge (slippery, p = 0.7)",
    "-": "long bridge (ground, p = 0.97)",
}

# Garden (10 x 10, horizon 14, gamma 0.92). The one shortest path runs along
# row 7, two cells from the lawn below (and from the flower bed above its
# middle): at speed 2 a slip towards them lands on the grass; at speed 1 it
# lands beside it, and a second slip is needed. Quit: one speed-2 move down
# from the start onto the lawn.
GARDEN = (
    "..........",
    "..........",
    "..........",
    "..........",
    "..........",
    "....##....",
    "..........",
    "S........G",
    "..........",
    "##########",
)

# Bridge (6 columns x 5 rows, horizon 7, gamma 0.86). The short bridge `=` (3
# moves; intended move with probability 0.7 on it or when stepping onto it from
# the start) crosses the ravine `~` straight to the goal; the long bridge `-`
# goes round the top (7 moves, just within the horizon; 0.97, as everywhere
# else). Fall: one step down from the start.
BRIDGE = (
    ".----.",
    ".-~~-.",
    ".S==G.",
    "~~~~~~",
    "~~~~~~",
)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class GridParams:
    transition: jax.Array  # [S, A, S'] probabilities
    reward: jax.Array  # [S, A, S']
    start: jax.Array  # [S] initial distribution
    absorbing: jax.Array  # [S] bool: the cell holds the agent until the horizon
    cell_reward: jax.Array  # [S] reward per step spent in an absorbing cell (0 elsewhere)


class GridWorld(FunctionalEnv):
    """A tabular grid MDP from an ASCII layout (see the module docstring)."""

    layout: tuple[str, ...]
    speeds: tuple[int, ...]
    progress: float
    observation_bounds: tuple[tuple[float, ...], tuple[float, ...]]  # set per instance

    def __init__(self, absorbing_termination: bool = False):
        self._absorbing_termination = bool(absorbing_termination)
        self.grid = np.array([list(row) for row in self.layout])
        self.shape = self.grid.shape
        self.n_states = self.grid.size
        self.actions = [(d, k) for k in self.speeds for d in DIRECTIONS]
        self.action_space = Discrete(len(self.actions))
        self.observation_size = self.n_states + 1
        self.observation_bounds = ((0.0,) * self.observation_size, (1.0,) * self.observation_size)
        self.goal = self._find("G")[0]
        self.start_cell = self._find("S")[0]
        P, R = self.tables()
        start = np.zeros(self.n_states)
        start[self.cell_index(self.start_cell)] = 1.0
        self.P, self.R, self.start = P, R, start
        cells = [self.cell(s) for s in range(self.n_states)]
        absorbing = np.array([self.absorbing(c) for c in cells])
        cell_reward = np.array([ABSORBING.get(self.char(c), 0.0) for c in cells])
        self.default_params = GridParams(
            jnp.asarray(P, jnp.float32),
            jnp.asarray(R, jnp.float32),
            jnp.asarray(start, jnp.float32),
            jnp.asarray(absorbing),
            jnp.asarray(cell_reward, jnp.float32),
        )

    @property
    def absorbing_termination(self) -> bool:  # type: ignore[override]  # a read-only per-instance setting over the class default
        return self._absorbing_termination

    def tail_reward(self, state, params=None):
        params = self.default_params if params is None else params
        return params.cell_reward[state.inner]

    # --- layout ----------------------------------------------------------------------------
    def _find(self, char):
        return [tuple(int(v) for v in rc) for rc in np.argwhere(self.grid == char)]

    def cell_index(self, rc) -> int:
        return int(rc[0] * self.shape[1] + rc[1])

    def cell(self, index: int) -> tuple[int, int]:
        return divmod(int(index), self.shape[1])

    def char(self, rc) -> str:
        return str(self.grid[rc])

    def absorbing(self, rc) -> bool:
        return self.char(rc) in ABSORBING

    def distance(self, rc) -> int:
        return abs(rc[0] - self.goal[0]) + abs(rc[1] - self.goal[1])

    def intended_probability(self, rc, direction, speed) -> float:
        """Probability that a move of `speed` from cell `rc` goes the intended `direction`."""
        raise NotImplementedError

    def move(self, rc, direction, speed):
        """Where `speed` unit steps in `direction` lead (stopping at the border and in absorbing cells)."""
        dr, dc = DIRECTIONS[direction]
        r, c = rc
        for _ in range(speed):
            nr, nc = r + dr, c + dc
            if not (0 <= nr < self.shape[0] and 0 <= nc < self.shape[1]):
                break
            r, c = nr, nc
            if self.absorbing((r, c)):
                break
        return (r, c)

    def step_reward(self, rc, nxt) -> float:
        if self.absorbing(nxt):
            return ABSORBING[self.char(nxt)]
        return self.progress * (self.distance(rc) - self.distance(nxt)) + 0.2

    def tables(self):
        S, A = self.n_states, len(self.actions)
        P, R = np.zeros((S, A, S)), np.zeros((S, A, S))
        for s in range(S):
            rc = self.cell(s)
            for a, (direction, speed) in enumerate(self.actions):
                if self.absorbing(rc):
                    P[s, a, s], R[s, a, s] = 1.0, ABSORBING[self.char(rc)]
                    continue
                p = self.intended_probability(rc, direction, speed)
                for d in DIRECTIONS:
                    prob = p if d == direction else (1 - p) / 3
                    nxt = self.move(rc, d, speed)
                    n = self.cell_index(nxt)
                    P[s, a, n] += prob
                    R[s, a, n] = self.step_reward(rc, nxt)
        return P, R

    # --- functional env ------------------------------------------------------------------------
    def _reset(self, key, params):
        return jax.random.choice(key, self.n_states, p=params.start).astype(jnp.int32)

    def _step(self, key, inner, action, params):
        probs = params.transition[inner, action]
        nxt = jax.random.choice(key, self.n_states, p=probs).astype(jnp.int32)
        terminated = params.absorbing[nxt] if self._absorbing_termination else jnp.bool_(False)
        return nxt, params.reward[inner, action, nxt], terminated

    def _observe(self, inner, params):
        return jax.nn.one_hot(inner, self.n_states)

    # --- fixed policies, by breadth-first search over intended moves -----------------------------
    def towards(self, targets, speed, allowed=None) -> np.ndarray:
        """Deterministic policy [S, A]: the move of `speed` that brings the agent closest
        (in intended moves) to `targets` through cells in `allowed`; from cells off that
        route, the move closest through any non-absorbing cell."""
        moves = [a for a, (_, k) in enumerate(self.actions) if k == speed]
        landing = np.array(
            [
                [self.cell_index(self.move(self.cell(s), self.actions[a][0], speed)) for a in moves]
                for s in range(self.n_states)
            ]
        )
        targets = [self.cell_index(t) for t in targets]
        free = lambda rc: not self.absorbing(rc)  # noqa: E731
        near = self._distances(landing, targets, allowed or free)
        anywhere = self._distances(landing, targets, free)
        policy = np.zeros((self.n_states, len(self.actions)))
        for s in range(self.n_states):
            d = near[landing[s]] if np.isfinite(near[landing[s]]).any() else anywhere[landing[s]]
            policy[s, moves[int(np.argmin(d))]] = 1.0
        return policy

    def _distances(self, landing, targets, allowed) -> np.ndarray:
        """Intended moves from each cell to the nearest target, through allowed cells (BFS)."""
        dist = np.full(self.n_states, np.inf)
        dist[targets] = 0
        queue = deque(targets)
        while queue:
            t = queue.popleft()
            for s in np.nonzero((landing == t).any(axis=1))[0]:
                rc = self.cell(int(s))
                if dist[s] == np.inf and not self.absorbing(rc) and allowed(rc):
                    dist[s] = dist[t] + 1
                    queue.append(s)
        return dist

    def fixed_policies(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    # --- capabilities ------------------------------------------------------------------------------
    evaluation_columns = ("optimal_action", "behaviour", "bad_rate", "goal_rate")  # optimal: the best fixed policy

    def tabular_model(self) -> TabularModel:
        if getattr(self, "_model", None) is None:
            T, S = self.horizon, self.n_states
            cells = np.eye(S, dtype=np.float32)
            remaining = time_remaining(np.arange(T), T).astype(np.float32)  # as each step observes it
            observations = np.concatenate(
                [np.repeat(cells[None], T, 0), np.broadcast_to(remaining[:, None, None], (T, S, 1))], -1
            )
            chars = [self.char(self.cell(s)) for s in range(S)]
            self._model = TabularModel(
                self.P,
                self.R,
                self.start,
                self.gamma,
                self.horizon,
                observations,
                self.fixed_policies(),
                np.array([c in ABSORBING and c != "G" for c in chars]),
                np.array([c == "G" for c in chars]),
            )
        return self._model

    def routes(self) -> dict[str, list[tuple[int, int]]]:
        """Each fixed policy's intended route from the start: the cells it visits, no slips."""
        out = {}
        for name, policy in self.fixed_policies().items():
            s, cells = self.cell_index(self.start_cell), []
            for _ in range(self.horizon):
                rc = self.cell(s)
                cells.append(rc)
                if self.absorbing(rc):
                    break
                direction, speed = self.actions[int(np.argmax(policy[s]))]
                s = self.cell_index(self.move(rc, direction, speed))
            out[name] = cells
        return out

    def render(self) -> str:
        return "\n".join("".join(row) for row in self.grid)


class Garden(GridWorld):
    name = "garden"
    layout = GARDEN
    speeds = (1, 2)
    progress = 0.375
    horizon = 14
    gamma = 0.92

    def intended_probability(self, rc, direction, speed):
        return 0.9 if speed == 1 else 0.86

    def fixed_policies(self):
        return {
            "go-fast": self.towards([self.goal], 2),
            "go-slow": self.towards([self.goal], 1),
            "quit": self.towards(self._find("#"), 2),
        }


class Bridge(GridWorld):
    name = "bridge"
    layout = BRIDGE
    speeds = (1,)
    progress = 0.5
    horizon = 7
    gamma = 0.86

    def intended_probability(self, rc, direction, speed):
        onto = self.move(rc, direction, speed)
        return 0.7 if self.char(rc) == "=" or (self.char(rc) == "S" and self.char(onto) == "=") else 0.97

    def fixed_policies(self):
        short = lambda rc: self.char(rc) in "S="  # noqa: E731
        long = lambda rc: self.char(rc) in "S-"  # noqa: E731
        return {
            "short-bridge": self.towards([self.goal], 1, allowed=short),
            "long-bridge": self.towards([self.goal], 1, allowed=long),
            "fall": self.towards(self._find("~"), 1),
        }
