"""Inference masks: which steps of a snippet the dynamics model must reconstruct at scan time.

Thesis 3.2.2. A mask has one bit per step of a snippet of ``Δ = C + R`` steps, ``True`` = masked;
the ``C`` context steps are always visible. For each count ``N`` of visible steps in the
reconstruction window from ``min_unmasked`` to ``max_unmasked``, :func:`candidate_masks` draws
``num_per_unmasked`` distinct random masks with exactly ``N`` visible there. :func:`select_masks`
scores every candidate by its mean validation error on masked positions, ``ε``, adjusts it to
``ε_adj = N**β · ε`` (masks with more visible steps reconstruct more easily, and β makes them pay
for it), and keeps the ``M`` lowest. The masks are fixed after fit and saved with the model.

Text form for printing (:func:`mask_to_string`): context ``c``, visible ``.``, masked ``#``, e.g.
``ccccc.##.#####``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from oodd_logs.errors import ConfigError

__all__ = ["MaskSelection", "candidate_masks", "select_masks", "mask_to_string", "mask_from_string", "check_saved_masks"]

#: Enumerate all ``comb(R, N)`` placements (then sample without replacement) when there are at
#: most this many; above it, rejection-sample, where collisions are rare.
_ENUMERATE_LIMIT = 4096


def _check_range(context_len: int, recon_len: int, min_unmasked: int, max_unmasked: int) -> None:
    if context_len < 0 or recon_len < 1:
        raise ConfigError(f"need context_len >= 0 and recon_len >= 1, got {context_len}, {recon_len}")
    if not 0 <= min_unmasked <= max_unmasked:
        raise ConfigError(f"need 0 <= min_unmasked <= max_unmasked, got {min_unmasked}, {max_unmasked}")
    if max_unmasked >= recon_len:
        # With every reconstruction step visible there is no masked position to score.
        raise ConfigError(
            f"max_unmasked ({max_unmasked}) must be below the reconstruction window length ({recon_len})"
        )


def candidate_masks(
    context_len: int,
    recon_len: int,
    min_unmasked: int,
    max_unmasked: int,
    num_per_unmasked: int,
    rng: np.random.Generator,
    counts: Sequence[int] | None = None,
) -> np.ndarray:
    """Random candidate inference masks, ``num_per_unmasked`` for each visible count ``N``.

    Args:
        context_len: ``C``, steps at the start that are always visible.
        recon_len: ``R``, steps after the context in which positions are masked.
        min_unmasked, max_unmasked: range of ``N``, visible steps in the reconstruction window
            (inclusive; ``max_unmasked < R`` so something is left to reconstruct).
        num_per_unmasked: masks drawn per ``N``; fewer when ``comb(R, N)`` is smaller (all of
            them are then used).
        rng: the only source of randomness.
        counts: the visible counts to draw for instead of the range (each ``0 <= N < R``).

    Returns:
        ``(K, C + R)`` bool, True = masked; ordered by ``N`` ascending, distinct rows, context
        columns all False, exactly ``N`` False among the last ``R`` columns of each row.
    """
    if counts is not None:
        counts = sorted({int(n) for n in counts})
        if not counts:
            raise ConfigError("visible_counts is empty")
        _check_range(context_len, recon_len, counts[0], counts[-1])
    else:
        _check_range(context_len, recon_len, min_unmasked, max_unmasked)
    if num_per_unmasked < 1:
        raise ConfigError(f"num_per_unmasked must be >= 1, got {num_per_unmasked}")
    rows: list[np.ndarray] = []
    for n_vis in counts if counts is not None else range(min_unmasked, max_unmasked + 1):
        total = math.comb(recon_len, n_vis)
        want = min(num_per_unmasked, total)
        if total <= _ENUMERATE_LIMIT:
            combos = list(itertools.combinations(range(recon_len), n_vis))
            picks = [combos[i] for i in rng.choice(total, size=want, replace=False)]
        else:
            seen: set[tuple[int, ...]] = set()
            picks = []
            while len(picks) < want:
                combo = tuple(sorted(int(i) for i in rng.choice(recon_len, size=n_vis, replace=False)))
                if combo not in seen:
                    seen.add(combo)
                    picks.append(combo)
        for combo in picks:
            recon = np.ones(recon_len, dtype=bool)
            recon[list(combo)] = False
            rows.append(np.concatenate([np.zeros(context_len, dtype=bool), recon]))
    return np.stack(rows)


@dataclass
class MaskSelection:
    """The chosen inference masks and the statistics they were chosen by.

    ``M`` chosen masks, ``K`` candidates, ``S`` validation snippets.

    Attributes:
        masks: ``(M, Δ)`` bool, True = masked, in order of ``eps_adj`` ascending.
        visible_counts: ``(M,)`` int, ``N`` of each chosen mask.
        eps: ``(M,)`` mean validation error on masked positions.
        eps_adj: ``(M,)`` ``N**β · eps``.
        errors: ``(S, M)`` per-snippet validation errors of the chosen masks.
        index: ``(M,)`` row of each chosen mask in ``candidates``.
        candidates: ``(K, Δ)`` all candidate masks.
        candidate_visible, candidate_eps, candidate_eps_adj: ``(K,)`` the same statistics for
            every candidate.
        context_len: ``C``, for printing.
        pwr: β used.
    """

    masks: np.ndarray
    visible_counts: np.ndarray
    eps: np.ndarray
    eps_adj: np.ndarray
    errors: np.ndarray
    index: np.ndarray
    candidates: np.ndarray
    candidate_visible: np.ndarray
    candidate_eps: np.ndarray
    candidate_eps_adj: np.ndarray
    context_len: int
    pwr: float

    def strings(self) -> list[str]:
        """Text form of each chosen mask (see :func:`mask_to_string`)."""
        return [mask_to_string(m, self.context_len) for m in self.masks]


def select_masks(
    candidates: np.ndarray,
    errors_fn: Callable[[np.ndarray], np.ndarray],
    num_masks: int,
    pwr: float,
    context_len: int,
    per_count: bool = False,
) -> MaskSelection:
    """Keep the ``num_masks`` candidates with the lowest ``ε_adj = N**pwr · ε``.

    With ``per_count`` each visible count ``N`` among the candidates keeps its share of the
    ``num_masks`` instead (as even as it goes, the counts with fewer visible steps first), its
    lowest ``ε_adj`` ones: detectors at every horizon, since a long hidden stretch always
    reconstructs worse than a short one yet sees changes that only build up over many steps.

    Args:
        candidates: ``(K, Δ)`` bool from :func:`candidate_masks`.
        errors_fn: ``masks (K, Δ) bool -> (S, K)`` validation errors on masked positions only.
            Called once with all candidates, so it can batch them.
        num_masks: ``M``.
        pwr: β >= 0; 0 means no adjustment. With β > 0 a mask with ``N = 0`` visible steps would
            get ``ε_adj = 0`` whatever its error, so ``N >= 1`` is then required.
        context_len: ``C`` (visible counts are taken over the steps after it).

    Returns:
        :class:`MaskSelection`. Ties in ``ε_adj`` keep candidate order (fewer visible first).
    """
    cand = np.asarray(candidates, dtype=bool)
    if cand.ndim != 2 or len(cand) == 0:
        raise ValueError(f"candidates must be a non-empty (K, Δ) array, got shape {cand.shape}")
    if np.any(cand[:, :context_len]):
        raise ValueError("candidate masks must leave the context window visible")
    if num_masks < 1:
        raise ConfigError(f"num_inf_masks must be >= 1, got {num_masks}")
    if num_masks > len(cand):
        raise ConfigError(
            f"num_inf_masks ({num_masks}) exceeds the {len(cand)} distinct candidate masks; "
            "raise num_per_unmasked, widen min/max_unmasked, or ask for fewer masks"
        )
    if not pwr >= 0:
        raise ConfigError(f"pwr must be >= 0, got {pwr}")
    visible = (~cand[:, context_len:]).sum(axis=1)
    if pwr > 0 and np.any(visible == 0):
        raise ConfigError("with pwr > 0, masks need at least one visible step (min_unmasked >= 1)")

    errs = np.asarray(errors_fn(cand), dtype=np.float64)
    if errs.ndim != 2 or errs.shape[1] != len(cand):
        raise ValueError(f"errors_fn must return (S, {len(cand)}) errors, got shape {errs.shape}")
    if errs.shape[0] == 0:
        raise ValueError("errors_fn returned no validation snippets")
    if not np.all(np.isfinite(errs)):
        raise ValueError("errors_fn returned non-finite errors")
    eps = errs.mean(axis=0)  # (K,)
    eps_adj = visible.astype(np.float64) ** float(pwr) * eps  # 0**0 == 1: β = 0 leaves ε as is
    if per_count:
        groups = np.unique(visible)  # ascending N
        base, extra = divmod(num_masks, len(groups))
        picked = []
        for g, n in enumerate(groups):
            rows = np.flatnonzero(visible == n)
            quota = base + (1 if g < extra else 0)
            if quota > len(rows):
                raise ConfigError(f"{quota} masks wanted with {n} visible steps but only {len(rows)} candidates; "
                                  "raise num_per_unmasked or ask for fewer masks")
            picked.append(rows[np.argsort(eps_adj[rows], kind="stable")[:quota]])
        chosen = np.concatenate(picked)
        order = chosen[np.argsort(eps_adj[chosen], kind="stable")]
    else:
        order = np.argsort(eps_adj, kind="stable")[:num_masks]
    return MaskSelection(
        masks=cand[order].copy(),
        visible_counts=visible[order].astype(np.int64),
        eps=eps[order],
        eps_adj=eps_adj[order],
        errors=errs[:, order],
        index=order.astype(np.int64),
        candidates=cand,
        candidate_visible=visible.astype(np.int64),
        candidate_eps=eps,
        candidate_eps_adj=eps_adj,
        context_len=int(context_len),
        pwr=float(pwr),
    )


def mask_to_string(mask: np.ndarray, context_len: int) -> str:
    """``(Δ,)`` bool mask -> e.g. ``"ccccc.##.#####"``: context ``c``, visible ``.``, masked ``#``."""
    m = np.asarray(mask, dtype=bool)
    return "c" * context_len + "".join("#" if b else "." for b in m[context_len:])


def mask_from_string(text: str) -> tuple[np.ndarray, int]:
    """Inverse of :func:`mask_to_string`: ``(mask (Δ,) bool, context_len)``."""
    context_len = len(text) - len(text.lstrip("c"))
    body = text[context_len:]
    if set(body) - {".", "#"}:
        raise ValueError(f"not a mask string: {text!r}")
    mask = np.array([False] * context_len + [ch == "#" for ch in body], dtype=bool)
    return mask, context_len


def check_saved_masks(value: object, context_len: int, snippet_len: int) -> np.ndarray:
    """Inference masks read back from a file as ``(M, Δ)`` bool, or ValueError saying what is wrong.

    ``value`` is what the artifact stores: a list of rows of bools (or a bool tensor). Every row
    must have exactly ``snippet_len`` bools (a longer row would mask a step outside the snippet),
    leave the ``context_len`` context steps visible and mask at least one step, since a detector
    judges the error on masked steps only.
    """
    import torch

    if isinstance(value, torch.Tensor):
        if value.dtype != torch.bool:
            raise ValueError(f"masks are a {value.dtype} tensor, not bool")
        rows = value.cpu().numpy()
    else:
        if not isinstance(value, (list, tuple)) or not value:
            raise ValueError("masks must be a non-empty list of rows of bools")
        for i, row in enumerate(value):
            if not isinstance(row, (list, tuple)) or not all(type(b) is bool for b in row):
                raise ValueError(f"mask {i} is not a list of bools")
            if len(row) != snippet_len:
                raise ValueError(
                    f"mask {i} has {len(row)} steps; the model's snippets have {snippet_len} "
                    f"(context {context_len} + reconstruction {snippet_len - context_len})"
                )
        rows = np.array(value, dtype=bool)
    if rows.ndim != 2 or rows.shape[0] == 0 or rows.shape[1] != snippet_len:
        raise ValueError(f"masks have shape {rows.shape}, expected (M >= 1, {snippet_len})")
    bad = np.flatnonzero(rows[:, :context_len].any(axis=1))
    if bad.size:
        raise ValueError(f"mask {int(bad[0])} masks a context step (the first {context_len} steps are always visible)")
    empty = np.flatnonzero(~rows.any(axis=1))
    if empty.size:
        raise ValueError(f"mask {int(empty[0])} masks no step; a detector judges the error on masked steps")
    return rows
