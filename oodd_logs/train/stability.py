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
from oodd_logs.io.spaces import BOX, SpaceSpec
from oodd_logs.model.snippets import FeatureEncoder

__all__ = ["UNSTABLE_GROWTH", "spectral_radius", "window_growth"]

#: a window over which the linearised dynamics more than double a deviation counts as unstable
UNSTABLE_GROWTH = 2.0


def spectral_radius(episodes: Sequence[Episode], observation_space: SpaceSpec,
                    action_space: SpaceSpec | None = None) -> float | None:
    """Largest ``|eigenvalue|`` of the fitted one-step map of the Box states; None when the
    observations are not Box or there are too few transitions to fit it."""
    if observation_space.kind != BOX:
        return None
    usable = [ep for ep in episodes if len(ep.observations) >= 3 and np.all(np.isfinite(ep.observations))
              and (action_space is None or ep.actions is not None)]
    if not usable:
        return None
    # the model's own features: standardised states (better conditioned, same eigenvalues), then
    # the actions one-hot or standardised
    encoder = FeatureEncoder(observation_space, action_space, use_actions=action_space is not None).fit(usable)
    lay = encoder.layout
    rows_x, rows_z, rows_y = [], [], []
    for ep in usable:
        tokens = encoder.encode(ep).astype(np.float64)
        states, actions = tokens[:, lay.state_slice], tokens[:-1, lay.action_slice]  # action t is taken from state t
        one = np.ones((len(tokens) - 2, 1))
        rows_x.append(np.hstack([states[1:-1], actions[1:], one]))  # regressors at step t
        rows_z.append(np.hstack([states[:-2], actions[1:], actions[:-1], one]))  # instruments: step t-1 in place of t
        rows_y.append(states[2:])
    X, Z, Y = np.vstack(rows_x), np.vstack(rows_z), np.vstack(rows_y)
    if len(X) < 4 * X.shape[1]:
        return None
    fitted, *_ = np.linalg.lstsq(Z, X, rcond=None)
    W, *_ = np.linalg.lstsq(Z @ fitted, Y, rcond=None)
    A = W[: Y.shape[1]].T
    radius = float(np.abs(np.linalg.eigvals(A)).max())
    return radius if np.isfinite(radius) else None


def window_growth(episodes: Sequence[Episode], observation_space: SpaceSpec, action_space: SpaceSpec | None,
                  steps: int) -> float | None:
    """:func:`spectral_radius` to the power ``steps``: how much the linearised dynamics amplify a
    deviation across a window of that many steps (None where the radius is)."""
    radius = spectral_radius(episodes, observation_space, action_space)
    return None if radius is None else float(radius ** int(steps))
