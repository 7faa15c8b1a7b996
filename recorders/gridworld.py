"""The thesis's 10x10 grid world, registered as ``oodd/GridWorld-v0``.

The agent starts in the top-left cell and must reach the bottom-right one. Cells are numbered
row-major, ``cell = row * size + col`` (so start 0, goal ``size**2 - 1``); the observation is the
cell index (``Discrete(size**2)``). Actions follow Gymnasium's FrozenLake convention:
``0 = left, 1 = down, 2 = right, 3 = up``, i.e. counter-clockwise order, so turning every
direction 90 degrees to the left is ``direction = (action + 1) % 4``.

Dynamics of one step, in this order:

1. ``direction = (action + rotation // 90) % 4``: ``rotation`` is 0 under nominal dynamics; the
   thesis's perturbation sets it to 90 (up -> left, left -> down, down -> right, right -> up).
2. With probability ``stochasticity`` (the thesis's ``p``) the move goes the opposite way.
3. A move off the grid is blocked: the agent stays where it is.
4. Observation noise: with probability ``obs_noise`` (0.1 in the thesis) the agent observes one of
   the neighbouring cells instead of its own, while its true cell is unchanged. The neighbour is
   drawn uniformly from the cells that exist (2 in a corner, 3 on an edge, 4 inside), so the noise
   rate is exactly ``obs_noise`` everywhere; clipping to the grid instead would make an edge cell
   report itself and lower the rate near the walls, where the episodes start and end.

Reward 1 on reaching the goal (which terminates the episode), 0 otherwise. Every random draw comes
from ``self.np_random``; a step draws the same number of values whatever happens, so two
environments reset with the same seed and fed the same actions share their random stream even if
one of them is perturbed.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from oodd_logs.errors import ConfigError

__all__ = ["GridWorldEnv", "GRIDWORLD_ID", "LEFT", "DOWN", "RIGHT", "UP", "register_gridworld"]

GRIDWORLD_ID = "oodd/GridWorld-v0"
LEFT, DOWN, RIGHT, UP = 0, 1, 2, 3
#: (d_row, d_col) per direction, in the action order above.
_MOVES = np.array([(0, -1), (1, 0), (0, 1), (-1, 0)], dtype=np.int64)


class GridWorldEnv(gym.Env):
    """A ``size`` x ``size`` grid with slip, rotated-action perturbation and noisy observations.

    Args:
        size: grid side length, cells.
        stochasticity: probability ``p`` that a move goes the opposite way.
        obs_noise: probability of observing a neighbouring cell instead of the true one.
        rotation: degrees the action->direction map is turned to the left; a multiple of 90.

    ``info`` of reset and step holds ``"state"``, the true cell index.
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}
    #: What the recorder names the observation (the row-major cell index) and the action.
    observation_names = ("cell",)
    action_names = ("move",)
    #: Parameters a perturbation sets to a value instead of multiplying (a nominal 0 cannot scale).
    oodd_absolute_parameters = frozenset({"rotation"})

    def __init__(
        self,
        size: int = 10,
        stochasticity: float = 0.1,
        obs_noise: float = 0.1,
        rotation: float = 0,
        render_mode: str | None = None,
    ) -> None:
        if size < 2:
            raise ConfigError(f"grid world size must be at least 2, got {size}")
        for name, p in (("stochasticity", stochasticity), ("obs_noise", obs_noise)):
            if not 0.0 <= p <= 1.0:
                raise ConfigError(f"grid world {name} must be a probability in [0, 1], got {p}")
        self.size = int(size)
        self.stochasticity = float(stochasticity)
        self.obs_noise = float(obs_noise)
        self.rotation = rotation
        self.render_mode = render_mode
        self.observation_space = spaces.Discrete(self.size * self.size)
        self.action_space = spaces.Discrete(4)
        self.goal = self.size * self.size - 1
        self.state = 0

    @property
    def rotation(self) -> float:
        """Degrees the action->direction map is turned to the left (0 nominal, 90 perturbed)."""
        return self._rotation

    @rotation.setter
    def rotation(self, degrees: float) -> None:
        if float(degrees) % 90 != 0:
            raise ConfigError(f"grid world rotation must be a multiple of 90 degrees, got {degrees}")
        self._rotation = float(degrees)
        self._turn = int(round(float(degrees) / 90)) % 4

    # ------------------------------------------------------------------ helpers
    def _rc(self, cell: int) -> tuple[int, int]:
        return divmod(int(cell), self.size)

    def _move(self, cell: int, direction: int) -> int:
        r, c = self._rc(cell)
        nr, nc = r + int(_MOVES[direction, 0]), c + int(_MOVES[direction, 1])
        if 0 <= nr < self.size and 0 <= nc < self.size:
            return nr * self.size + nc
        return int(cell)  # off the grid: blocked

    def neighbours(self, cell: int) -> list[int]:
        """The cells one move away from ``cell`` that exist, in action order."""
        out = []
        for d in range(4):
            n = self._move(cell, d)
            if n != cell:
                out.append(n)
        return out

    def _observe(self) -> int:
        # Two draws every time, used or not, so the random stream does not depend on the state.
        noisy, pick = self.np_random.random(2)
        if noisy < self.obs_noise:
            nbrs = self.neighbours(self.state)
            return int(nbrs[int(pick * len(nbrs))])
        return int(self.state)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
        super().reset(seed=seed)
        self.state = 0
        return self._observe(), {"state": int(self.state)}

    def step(self, action: Any) -> tuple[int, float, bool, bool, dict[str, Any]]:
        a = int(action)
        if not 0 <= a < 4:
            raise ValueError(f"grid world action must be 0..3, got {action!r}")
        direction = (a + self._turn) % 4
        if self.np_random.random() < self.stochasticity:
            direction = (direction + 2) % 4  # slip: the opposite way
        self.state = self._move(self.state, direction)
        terminated = self.state == self.goal
        reward = 1.0 if terminated else 0.0
        return self._observe(), reward, bool(terminated), False, {"state": int(self.state)}

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        rows = []
        for r in range(self.size):
            row = ""
            for c in range(self.size):
                cell = r * self.size + c
                row += "A" if cell == self.state else ("G" if cell == self.goal else ".")
            rows.append(row)
        return "\n".join(rows)


def register_gridworld() -> None:
    """Register ``oodd/GridWorld-v0`` (100 steps per episode) once per process."""
    if GRIDWORLD_ID not in gym.registry:
        gym.register(id=GRIDWORLD_ID, entry_point="oodd_logs.recorders.gridworld:GridWorldEnv", max_episode_steps=100)


register_gridworld()
