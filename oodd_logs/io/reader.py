"""Read episode logs: MCAP files in the format of :mod:`oodd_logs.io.logformat`.

The reader walks the file once, front to back, chunk by chunk, and hands out each episode as
soon as its final observation and every step before it have arrived, so memory is bounded by the
open episodes, not the file. It reads damaged files as far as they go and says what it salvaged:

* a file cut mid-chunk, or whose writer never called ``finish()``: every complete chunk is read,
  the report says how many steps were recovered and which episode was cut;
* a chunk whose data is corrupt (bad compression or CRC): that chunk is skipped and named;
* every episode's steps are checked: steps read out of order (chunks swapped) are put back in
  step order, extra copies (a chunk or message duplicated) are dropped, the first kept, and
  missing steps (a chunk removed, a start or tail lost) are counted, where the log clock says how
  many; counts in :class:`ReadReport`, each named in a warning with the episode and steps;
* episodes with missing steps, steps whose log time goes back, or non-finite observations are
  split into the valid runs around the bad steps, so no snippet spans them.

Errors the reader cannot get past (empty file, not MCAP, no episode topic) raise
:class:`~oodd_logs.errors.LogFormatError` with the file name in the message. The records come
from :func:`oodd_logs.io.mcapread.walk`; step parsing and the per-episode bookkeeping are in
:mod:`oodd_logs.io.steps`.
"""

from __future__ import annotations

import os
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from oodd_logs.errors import LogFormatError
from oodd_logs.io.logformat import EPISODE_METADATA, EPISODE_TOPIC, LOG_METADATA, STEP_SCHEMA_NAME, LogHeader
from oodd_logs.io.mcapread import Damage, check_mcap_file, walk
from oodd_logs.io.steps import _Accumulator, _Done, _intervals, _parse_step, _ranges, _warn_copies, _warn_strays

__all__ = ["Episode", "ReadReport", "INTEGRITY_FIELDS", "EpisodeLog", "LogData", "read_log", "iter_episodes"]

@dataclass
class Episode:
    """One episode (or one contiguous valid run of it), as arrays.

    ``n`` is the number of transitions. Observations include the final one, as in Minari.

    Attributes:
        episode_id: id within the file.
        observations: ``(n + 1, *obs_shape)``.
        actions: ``(n, *act_shape)``, or None when the log records no actions.
        rewards, terminations, truncations: ``(n,)``.
        perturbed: ``(n,)`` bool, ground truth: transition ``t -> t+1`` ran under perturbed dynamics.
        log_times_ns: ``(n + 1,)`` int64, log time of each observation, ns.
        first_step: step index of ``observations[0]`` within the recorded episode (non-zero for a
            run that follows missing or invalid steps).
        metadata: the episode's ``oodd.episode`` record (string values), if any.
        complete: the final observation was read (False for an episode cut by damage).
    """

    episode_id: int
    observations: np.ndarray
    actions: np.ndarray | None
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    perturbed: np.ndarray
    log_times_ns: np.ndarray
    first_step: int = 0
    metadata: dict[str, str] = field(default_factory=dict)
    complete: bool = True

    @property
    def num_steps(self) -> int:
        """Number of transitions ``n``."""
        return int(len(self.observations) - 1)

    @property
    def num_observations(self) -> int:
        return int(len(self.observations))

    @property
    def observation_perturbed(self) -> np.ndarray:
        """``(n + 1,)`` bool: observation ``t`` was produced by perturbed dynamics (``perturbed[t-1]``)."""
        out = np.zeros(self.num_observations, dtype=bool)
        out[1:] = self.perturbed
        return out

    @property
    def onset_step(self) -> int | None:
        """First transition index (within the recorded episode) under perturbed dynamics, or None."""
        idx = np.flatnonzero(self.perturbed)
        return int(idx[0]) + self.first_step if idx.size else None


@dataclass
class ReadReport(Damage):
    """What happened while reading one file.

    The step counts are the integrity check of the episodes (in messages, one per observation):
    ``lost_steps`` an episode should hold but the file does not, ``duplicate_steps`` dropped as
    extra copies (of which ``conflicting_steps`` disagreed with the copy kept),
    ``out_of_order_steps`` read after a later step of their episode and put back in order, and
    ``time_errors`` steps whose log time is not after the previous step's. ``orphan_messages``
    came before their channel's record, or on a channel never declared (a file out of shape).
    The file's own damage (cut, corrupt chunks, damaged records) is counted by the walk, as in
    :class:`~oodd_logs.io.mcapread.Damage`.
    """

    bad_steps: int = 0
    messages_read: int = 0
    cut_episodes: list[int] = field(default_factory=list)
    topics: dict[str, int] = field(default_factory=dict)
    lost_steps: int = 0
    duplicate_steps: int = 0
    out_of_order_steps: int = 0
    conflicting_steps: int = 0
    time_errors: int = 0
    orphan_messages: int = 0

    @property
    def damaged(self) -> bool:
        return (
            self.truncated
            or self.corrupt_chunks > 0
            or self.bad_records > 0
            or self.bad_steps > 0
            or bool(self.cut_episodes)
            or self.lost_steps > 0
            or self.duplicate_steps > 0
            or self.out_of_order_steps > 0
            or self.time_errors > 0
            or self.orphan_messages > 0
        )

    def integrity(self) -> dict[str, int]:
        """The step counts, as the JSON fields ``info`` and ``scan`` report."""
        return {k: getattr(self, k) for k in INTEGRITY_FIELDS}

    def summary(self) -> str:
        """One line on what was salvaged, or ``""`` for an undamaged file."""
        if not self.damaged:
            return ""
        parts = []
        if self.truncated:
            parts.append("truncated")
        if self.corrupt_chunks:
            parts.append(f"{self.corrupt_chunks} corrupt chunk(s) skipped")
        if self.bad_records:
            parts.append(f"{self.bad_records} damaged record(s) skipped")
        if self.bad_steps:
            parts.append(f"{self.bad_steps} invalid step message(s) skipped")
        if self.lost_steps:
            parts.append(f"{self.lost_steps} step(s) lost")
        if self.duplicate_steps:
            parts.append(f"{self.duplicate_steps} duplicate step(s) dropped")
        if self.out_of_order_steps:
            parts.append(f"{self.out_of_order_steps} step(s) out of order, put back in order")
        if self.time_errors:
            parts.append(f"{self.time_errors} step(s) with log times out of order")
        if self.orphan_messages:
            parts.append(f"{self.orphan_messages} message(s) before or without their channel record")
        cut = f"; episode(s) {', '.join(map(str, self.cut_episodes))} cut" if self.cut_episodes else ""
        kept = self.messages_read - self.duplicate_steps
        return f"{self.path}: damaged ({', '.join(parts)}); recovered {kept} steps{cut}"


#: The integrity counts of a :class:`ReadReport`, as JSON field names.
INTEGRITY_FIELDS = ("lost_steps", "duplicate_steps", "out_of_order_steps", "conflicting_steps", "time_errors")


class EpisodeLog:
    """An episode log on disk, read lazily.

    ``header`` is read from the file's ``oodd.log`` metadata (a short read near the start);
    ``iter_episodes()`` streams the episodes; ``report`` fills in as the file is read.

    Args:
        path: the MCAP file.
        topic: the episode channel's topic (default :data:`~oodd_logs.io.logformat.EPISODE_TOPIC`;
            a channel whose schema is named ``oodd_logs.EpisodeStep`` is found on any topic).
    """

    def __init__(self, path: str | os.PathLike[str], topic: str | None = None) -> None:
        #: the format's step messages always carry the perturbation label
        self.has_ground_truth = True
        self.path = os.fspath(path)
        self.topic = topic
        self.report = ReadReport(self.path)
        self._header: LogHeader | None = None
        self._episode_md: dict[int, dict[str, str]] = {}
        check_mcap_file(self.path)

    # ------------------------------------------------------------------ header
    @property
    def header(self) -> LogHeader:
        if self._header is None:
            self._header = self._read_header()
        return self._header

    def _read_header(self) -> LogHeader:
        # Our writer puts the record right after the MCAP header, so this walk stops at once;
        # a file without it is walked to the end to list its topics in the error.
        topics: set[str] = set()
        for kind, ev in walk(self.path, ReadReport(self.path)):
            if kind == "metadata" and ev[0] == LOG_METADATA:
                return LogHeader.from_metadata(ev[1], source=self.path)
            if kind == "channel":
                topics.add(ev.topic)
        found = ", ".join(sorted(topics)) or "none"
        raise LogFormatError(
            f"{self.path}: not an oodd-logs episode log (no {LOG_METADATA!r} metadata record); topics in file: {found}"
        )

    # ------------------------------------------------------------------ episodes
    def iter_episodes(self) -> Iterator[Episode]:
        """Stream the episodes (valid runs), each once its final observation and every step before it
        are read, in whatever order the file holds them; the others at the end of the file.

        Every episode's steps are checked: steps read again are dropped (the first copy kept),
        steps read out of order are put back in step order, and missing steps split the episode;
        each is counted in :attr:`report` and named in a warning.
        """
        header = self.header
        report = self.report = ReadReport(self.path)
        schemas: dict[int, str] = {}
        episode_channels: set[int] = set()
        channel_topics: dict[int, str] = {}
        open_eps: dict[int, _Accumulator] = {}
        done: dict[int, _Done] = {}
        has_actions = header.action_space is not None
        dt = header.dt_ns
        crc32 = zlib.crc32

        def take(cid: int, log_time: int, payload: bytes) -> tuple[int, _Accumulator] | None:
            """Add one step message to its episode; returns the episode when that completes it."""
            try:
                eid, step, obs, act, rew, term, trunc, pert = _parse_step(payload)
            except ValueError as exc:
                report.bad_steps += 1
                if report.bad_steps <= 5:
                    report.warn(f"message at log time {log_time} is not a valid episode step ({exc}); skipped")
                return None
            report.messages_read += 1
            fp = crc32(payload) ^ (log_time & 0xFFFF_FFFF)  # tells disagreeing copies of a step apart
            gone = done.get(eid)
            if gone is not None:  # a later copy of an episode already handed out
                gone.late_copy(step, fp)
                return None
            acc = open_eps.get(eid)
            if acc is None:
                acc = open_eps[eid] = _Accumulator(log_time - step * dt)
            if step > acc.max_step:  # the usual case: the next step, or a later one after a gap
                acc.max_step = step
                if acc.index is not None:
                    acc.index[step] = len(acc.steps)
            else:  # a copy of a step read before, or one that comes late
                if acc.index is None:
                    acc.index = {s: i for i, s in enumerate(acc.steps)}
                pos = acc.index.get(step)
                if pos is not None:
                    acc.dups.append(step)
                    if acc.prints[pos] != fp:
                        acc.conflicts.append(step)
                    return None
                acc.late.append(step)
                acc.index[step] = len(acc.steps)
            acc.steps.append(step)
            acc.obs.append(obs)
            acc.act.append(act)
            acc.rew.append(rew)
            acc.term.append(term)
            acc.trunc.append(trunc)
            acc.pert.append(pert)
            acc.times.append(log_time)
            acc.prints.append(fp)
            if not has_actions:
                return None  # no final marker: episodes end with the file
            if act is None and acc.final_step is None:
                acc.final, acc.final_step = True, step
                acc.below = sum(1 for s in acc.steps if s <= step)
            elif acc.final_step is not None and step <= acc.final_step:
                acc.below += 1
            if acc.final_step is not None and acc.below == acc.final_step + 1:
                del open_eps[eid]
                done[eid] = _Done.of(acc)
                return eid, acc
            return None

        # messages on a channel whose record has not come yet (a damaged file may hold it only in
        # its summary): held until it comes, then read
        pending: dict[int, list[tuple[int, int, bytes]]] = {}
        for kind, ev in walk(self.path, report):
            if kind == "message":
                cid = ev[0]
                topic = channel_topics.get(cid)
                if topic is None:
                    pending.setdefault(cid, []).append(ev)
                    continue
                report.topics[topic] += 1
                if cid in episode_channels:
                    complete = take(*ev)
                    if complete is not None:
                        yield from self._finish(*complete, report)
            elif kind == "channel":
                cid, sid, topic, enc = ev.id, ev.schema_id, ev.topic, ev.message_encoding
                channel_topics[cid] = topic
                report.topics.setdefault(topic, 0)
                wanted = topic == (self.topic or EPISODE_TOPIC) or schemas.get(sid) == STEP_SCHEMA_NAME
                if self.topic is not None:
                    wanted = topic == self.topic
                if wanted:
                    if enc != "json":
                        raise LogFormatError(f"{self.path}: episode topic {topic!r} has encoding {enc!r}, expected 'json'")
                    episode_channels.add(cid)
                held = pending.pop(cid, ())
                report.topics[topic] += len(held)
                report.orphan_messages += len(held)
                if held and wanted:
                    report.warn(f"{len(held)} message(s) on {topic!r} came before its channel record; read them there")
                    for msg in held:
                        complete = take(*msg)
                        if complete is not None:
                            yield from self._finish(*complete, report)
            elif kind == "schema":
                schemas[ev.id] = ev.name
            elif kind == "metadata" and ev[0] == EPISODE_METADATA:
                try:
                    self._episode_md[int(ev[1]["episode_id"])] = ev[1]
                except (KeyError, ValueError):
                    report.warn(f"an {EPISODE_METADATA!r} record has no valid episode_id; ignored")
        if not episode_channels and report.truncated:
            raise LogFormatError(f"{self.path}: cut before its first complete chunk; no episode data to salvage")
        if not episode_channels:
            found = ", ".join(f"{t} ({n} msgs)" for t, n in sorted(report.topics.items())) or "none"
            raise LogFormatError(f"{self.path}: no episode topic {self.topic or EPISODE_TOPIC!r}; topics in file: {found}")
        if pending:
            n = sum(map(len, pending.values()))
            report.orphan_messages += n
            ids = ", ".join(map(str, sorted(pending)))
            report.warn(f"{n} message(s) on channel id(s) {ids}, which the file never declares; skipped")
        length = self._clock_lengths(open_eps, done)
        for eid, acc in list(open_eps.items()):
            del open_eps[eid]
            done[eid] = _Done.of(acc)
            yield from self._finish(eid, acc, report, length(eid))
        for eid in self._episode_md:
            if eid not in done:  # its metadata record is all the file holds of it
                n = length(eid)
                lost = n if n is not None else int(has_actions)  # at least its final observation
                report.lost_steps += lost
                report.cut_episodes.append(eid)
                how_many = f"its {n} steps are lost" if n is not None else "the log does not say how many steps it had"
                report.warn(f"episode {eid} was cut before its first step: no step read ({how_many})")
        for eid, gone in done.items():
            _warn_copies(report, eid, gone.dups, gone.conflicts)
            if gone.strays:
                _warn_strays(report, eid, np.unique(gone.strays), len(gone.strays), gone.final_step)
        if report.damaged:
            report.warn(report.summary().split(": ", 1)[1])

    def _clock_lengths(self, open_eps: dict[int, _Accumulator], done: dict[int, _Done]) -> Any:
        """A function: episode id -> how many steps the episode had by the log clock, or None.

        The format puts episodes on one clock, each starting ``dt_ns`` after the previous one's
        final observation, so an episode's length is the time to the next episode's start over
        ``dt_ns``; starts come from the ``oodd.episode`` records (which live outside the chunks),
        else from the first step read. None for the last episode, or where the times do not fit.
        """
        dt = self.header.dt_ns
        starts: dict[int, int] = {eid: d.start_ns for eid, d in done.items()}
        starts.update({eid: a.start_ns for eid, a in open_eps.items()})
        for eid, md in self._episode_md.items():
            try:
                starts[eid] = int(md["start_time_ns"])
            except (KeyError, ValueError):
                pass
        points = np.unique(np.fromiter(starts.values(), dtype=np.int64, count=len(starts)))

        def length(eid: int) -> int | None:
            start = starts.get(eid)
            if start is None or dt <= 0:
                return None
            i = int(np.searchsorted(points, start, side="right"))
            if i >= len(points):
                return None
            span = int(points[i]) - start
            return span // dt if span % dt == 0 else None

        return length

    def _finish(self, eid: int, acc: _Accumulator, report: ReadReport, clock_length: int | None = None) -> Iterator[Episode]:
        """Check one episode's steps (order, copies, gaps, times), report what is wrong, and yield
        its valid runs. ``clock_length``: how many steps the log clock says it had, if known."""
        header = self.header
        has_actions = header.action_space is not None
        steps = np.asarray(acc.steps, dtype=np.int64)
        order = np.argsort(steps, kind="stable")
        steps = steps[order]
        if acc.late:
            report.out_of_order_steps += len(acc.late)
            report.warn(f"episode {eid}: step(s) {_ranges(np.unique(acc.late))} read out of order; put back in step order")
        _warn_copies(report, eid, acc.dups, acc.conflicts)
        final = acc.final_step if has_actions else None
        if final is not None and steps.size and steps[-1] > final:
            beyond = steps > final
            _warn_strays(report, eid, steps[beyond], int(beyond.sum()), final)
            order, steps = order[~beyond], steps[~beyond]
        self._check_lost(eid, steps, final, clock_length, report, has_actions)
        times = np.asarray([acc.times[i] for i in order], dtype=np.int64)
        back = np.flatnonzero(np.diff(times) <= 0)  # g: step g + 1's log time is not after step g's
        if back.size:
            report.time_errors += int(back.size)
            report.warn(
                f"episode {eid}: the log time of step(s) {_ranges(steps[back + 1])} is not after the previous step's; split there"
            )
        try:
            obs = header.observation_space.to_array([acc.obs[i] for i in order])
        except (ValueError, TypeError) as exc:
            report.warn(f"episode {eid}: observations do not match the observation space ({exc}); episode skipped")
            return
        n = len(steps)
        valid = np.ones(n, dtype=bool)
        if not header.observation_space.is_discrete:
            finite = np.isfinite(obs.reshape(n, -1)).all(axis=1)
            if not finite.all():
                bad = steps[~finite]
                report.warn(f"episode {eid}: non-finite observation at step(s) {_ranges(bad)}; split around them")
                valid &= finite
        acts = None
        if header.action_space is not None:
            # JSON values are flat; the final observation's missing action becomes zeros
            filler = np.zeros(header.action_space.flat_size, dtype=header.action_space.dtype).tolist()
            if header.action_space.kind == "discrete":
                filler = header.action_space.start
            try:
                acts = header.action_space.to_array([acc.act[i] if acc.act[i] is not None else filler for i in order])
            except (ValueError, TypeError) as exc:
                report.warn(f"episode {eid}: actions do not match the action space ({exc}); episode skipped")
                return
        rew = np.array([np.nan if acc.rew[i] is None else acc.rew[i] for i in order], dtype=np.float64)
        term = np.asarray([acc.term[i] for i in order], dtype=bool)
        trunc = np.asarray([acc.trunc[i] for i in order], dtype=bool)
        pert = np.asarray([acc.pert[i] for i in order], dtype=bool)
        # A run ends at a gap, at a step whose log time goes back, at an invalid observation, or at
        # the end. Inside a run every step but the last carries an action; the final observation's
        # row is dropped from actions.
        brk = np.zeros(n, dtype=bool)
        brk[np.flatnonzero(np.diff(steps) > 1)] = True
        brk[back] = True
        md = self._episode_md.get(eid, {})
        start = 0
        while start < n:
            while start < n and not valid[start]:
                start += 1
            if start >= n:
                break
            stop = start
            while stop + 1 < n and valid[stop + 1] and not brk[stop]:
                stop += 1
            sl = slice(start, stop + 1)
            tr = slice(start, stop)  # transitions out of observations start..stop-1
            yield Episode(
                episode_id=int(eid),
                observations=obs[sl],
                actions=None if acts is None else acts[tr],
                rewards=rew[tr],
                terminations=term[tr],
                truncations=trunc[tr],
                perturbed=pert[tr],
                log_times_ns=times[sl],
                first_step=int(steps[start]),
                metadata=md,
                complete=bool(acc.final and stop == n - 1) if header.action_space is not None else True,
            )
            start = stop + 1

    @staticmethod
    def _check_lost(
        eid: int, steps: np.ndarray, final: int | None, clock_length: int | None, report: ReadReport, has_actions: bool
    ) -> None:
        """Count and name the steps an episode lacks: before its first step read, in gaps, and after its
        last (up to its final observation, or to the length the log clock gives)."""
        if steps.size and steps[0] > 0:
            report.lost_steps += int(steps[0])
            report.warn(f"episode {eid}: {_intervals([(0, int(steps[0]) - 1)])} missing (its start is lost)")
        gaps = np.flatnonzero(np.diff(steps) > 1)
        if gaps.size:
            holes = [(int(steps[g]) + 1, int(steps[g + 1]) - 1) for g in gaps]
            n = sum(b - a + 1 for a, b in holes)
            report.lost_steps += n
            report.warn(f"episode {eid}: {_intervals(holes)} missing ({n} lost); split there")
        last_read = int(steps[-1]) if steps.size else -1
        if final is not None:
            return  # the final observation was read: nothing is missing after it
        end = clock_length - 1 if clock_length is not None and clock_length - 1 > last_read else None
        if end is not None:
            n = end - last_read
            report.lost_steps += n
            if has_actions:
                report.cut_episodes.append(eid)
                report.warn(
                    f"episode {eid} was cut after step {last_read}: {_intervals([(last_read + 1, end)])} "
                    f"missing ({n} lost, by the log clock), its final observation among them"
                )
            else:
                report.warn(
                    f"episode {eid}: {_intervals([(last_read + 1, end)])} missing at its end ({n} lost, by the log clock)"
                )
        elif has_actions:
            report.lost_steps += 1
            report.cut_episodes.append(eid)
            report.warn(
                f"episode {eid} was cut after {last_read + 1} steps (no final observation; at least 1 step lost, "
                "the log does not say how many)"
            )


@dataclass
class LogData:
    """A whole log in memory: header, episodes, and the read report."""

    path: str
    header: LogHeader
    episodes: list[Episode]
    report: ReadReport

    @property
    def num_steps(self) -> int:
        return sum(e.num_steps for e in self.episodes)


def read_log(path: str | os.PathLike[str], topic: str | None = None) -> LogData:
    """Read a whole episode log into memory (see :class:`EpisodeLog` to stream instead)."""
    log = EpisodeLog(path, topic)
    episodes = list(log.iter_episodes())
    return LogData(log.path, log.header, episodes, log.report)


def iter_episodes(path: str | os.PathLike[str], topic: str | None = None) -> Iterator[Episode]:
    """Stream the episodes of one log."""
    return EpisodeLog(path, topic).iter_episodes()
