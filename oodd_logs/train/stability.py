"""How fast the training episodes' dynamics amplify a small deviation: the linearised growth.

A masked reconstruction of a long hidden stretch has to carry the state across it. In an unstable
system (CartPole's pole) any uncertainty about where the stretch starts grows along the unstable
mode, so a long hidden stretch is reconstructed far above the observation noise and a mild change
drowns in that error; detectors there should hide a few steps between visible ones. In a stable
system (MountainCar) a long stretch stays predictable and integrates a small change over many
steps. :func:`window_growth` measures which case a set of episodes is in: it fits the linear
one-step map ``x_{t+1} = A x_t + B u_t + c`` and returns the largest ``|eigenvalue(A)|`` raised
to the reconstruction window's length. The fit uses the previous step's observation as an
instrument for the current one (two-stage least squares), because the observation noise on
``x_t`` would otherwise shrink ``A`` towards zero and hide the instability.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from oodd_logs.io.reader import Episode
from oodd_logs.io.spaces import BOX, DISCRETE, SpaceSpec

__all__ = ["UNSTABLE_GROWTH", "spectral_radius", "window_growth"]

#: a window over which the linearised dynamics more than double a deviation counts as unstable
UNSTABLE_GROWTH = 2.0


def _action_features(actions: np.ndarray | None, space: SpaceSpec | None, n: int) -> np.ndarray:
    if actions is None or space is None:
        return np.zeros((n, 0))
    a = np.asarray(actions)
    if space.kind == DISCRETE:
        size = int(space.n)
        idx = np.clip(a.reshape(-1).astype(np.int64) - int(space.start), 0, size - 1)
        return np.eye(size)[idx]
    if space.kind == BOX:
        return a.reshape(len(a), -1).astype(np.float64)
    return np.zeros((n, 0))  # MultiDiscrete actions: left out of the linear map


def spectral_radius(episodes: Sequence[Episode], observation_space: SpaceSpec,
                    action_space: SpaceSpec | None = None) -> float | None:
    """Largest ``|eigenvalue|`` of the fitted one-step map of the Box states; None when the
    observations are not Box or there are too few transitions to fit it."""
    if observation_space.kind != BOX:
        return None
    rows_x, rows_z, rows_y = [], [], []
    for ep in episodes:
        obs = np.asarray(ep.observations, dtype=np.float64).reshape(len(ep.observations), -1)
        if len(obs) < 3 or not np.all(np.isfinite(obs)):
            continue
        u = _action_features(ep.actions, action_space, len(obs) - 1)  # (n, k): the action from each step
        one = np.ones((len(obs) - 2, 1))
        rows_x.append(np.hstack([obs[1:-1], u[1:], one]))  # regressors at step t
        rows_z.append(np.hstack([obs[:-2], u[1:], u[:-1], one]))  # instruments: step t-1 in place of t
        rows_y.append(obs[2:])
    if not rows_x:
        return None
    X, Z, Y = np.vstack(rows_x), np.vstack(rows_z), np.vstack(rows_y)
    d = Y.shape[1]
    if len(X) < 4 * X.shape[1]:
        return None
    scale = X[:, :d].std(axis=0)
    scale[scale == 0] = 1.0
    X[:, :d] /= scale  # the same map in standard units: better conditioned, same eigenvalues
    Z[:, :d] /= scale
    Y = Y / scale
    fitted, *_ = np.linalg.lstsq(Z, X, rcond=None)
    W, *_ = np.linalg.lstsq(Z @ fitted, Y, rcond=None)
    A = W[:d].T
    radius = float(np.abs(np.linalg.eigvals(A)).max())
    return radius if np.isfinite(radius) else None


def window_growth(episodes: Sequence[Episode], observation_space: SpaceSpec, action_space: SpaceSpec | None,
                  steps: int) -> float | None:
    """:func:`spectral_radius` to the power ``steps``: how much the linearised dynamics amplify a
    deviation across a window of that many steps (None where the radius is)."""
    radius = spectral_radius(episodes, observation_space, action_space)
    return None if radius is None else float(radius ** int(steps))
