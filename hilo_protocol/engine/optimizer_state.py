"""Restore the optimiser from its snapshot and the journal, and save snapshots atomically.

The journal is the source of truth; the snapshot (written after the journal) is a cache
that may lag it by one ask or tell. Each snapshot is *bound* to its journal: a first
line names the participant, study and optimiser seed it belongs to, how many
generations it has told (and whether one is pending), a digest of those generations'
populations and costs as journaled, and a checksum of the optimiser state that follows::

    HILO-STATE 1 {"participant": "S1", "study": "quick", "seed": ..., "generation": 2,
                  "pending": false, "populations_sha256": "...", "state_sha256": "..."}
    HILO-OPTIMIZER 1 cmaes
    <the optimiser's payload>

:func:`restore_optimizer` uses the snapshot only if its binding matches the journal and
the optimiser in it agrees with the journal (its pending population is the journaled
one, its mean and σ after the last told generation are the journaled ones); otherwise
it logs why in one line and rebuilds the optimiser from the seed by replaying the
journal. Snapshots of earlier releases (no binding line) are checked the second way
only. Either way the journaled asks and tells the snapshot lacks are replayed, and
every re-asked population must equal the journaled one.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hilo_protocol.engine.progress import Progress, progress_from_events
from hilo_protocol.errors import UserError
from hilo_protocol.optimizer import Optimizer, OptimizerSettings, make_optimizer
from hilo_protocol.storage.atomic import atomic_write
from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.journal import Event

log = logging.getLogger(__name__)

#: First word of a bound snapshot's first line, and the binding's layout version.
BINDING_MAGIC = b"HILO-STATE"
BINDING_VERSION = 1


@dataclass(frozen=True)
class SnapshotOwner:
    """Whose optimiser a snapshot holds: participant, study and the optimiser's seed."""

    participant: str
    study: str
    seed: int


@dataclass(frozen=True)
class RestoredOptimizer:
    """The optimiser as the journal says it is, and why the snapshot was not used."""

    optimizer: Optimizer
    rejected: str | None = None  # None: the snapshot was used, or there was none


class _Mismatch(Exception):
    """The optimiser does not reproduce a journaled population."""


# -- the populations as journaled --------------------------------------------------------
def _canonical(value: object) -> bytes:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def populations_digest(events: Sequence[Event], told: int, pending: bool) -> str | None:
    """SHA-256 of the journaled populations an optimiser at this point has seen.

    Generations ``1..told`` with their candidates and told costs, and generation
    ``told + 1``'s candidates if ``pending``, exactly as journaled. ``None`` if the
    journal lacks any of them (the optimiser would be ahead of the journal).
    """
    asked: dict[int, Any] = {}
    costs: dict[int, Any] = {}
    for event in events:
        if event["event"] == EventName.generation_asked:
            asked[event["generation"]] = event["candidates"]
        elif event["event"] == EventName.generation_told:
            costs[event["generation"]] = event["costs"]
    covered = []
    for generation in range(1, told + 1 + int(pending)):
        is_told = generation <= told
        if generation not in asked or (is_told and generation not in costs):
            return None
        covered.append({"generation": generation, "candidates": asked[generation],
                        "costs": costs[generation] if is_told else None})
    return hashlib.sha256(_canonical(covered)).hexdigest()


def _state_digest(state: bytes) -> str:
    return hashlib.sha256(state).hexdigest()


# -- the file ------------------------------------------------------------------------------
def bind_snapshot(state: bytes, owner: SnapshotOwner, generation: int, pending: bool,
                  events: Sequence[Event]) -> bytes:
    """The snapshot file's bytes: the binding line, then the optimiser's ``state``."""
    binding = {**asdict(owner), "generation": generation, "pending": pending,
               "populations_sha256": populations_digest(events, generation, pending),
               "state_sha256": _state_digest(state)}
    return b"%s %d %s\n" % (BINDING_MAGIC, BINDING_VERSION, _canonical(binding)) + state


def unbind_snapshot(data: bytes) -> tuple[dict[str, Any] | None, bytes]:
    """Split a snapshot file into (binding, optimiser state).

    The binding is ``None`` for a snapshot of an earlier release (the optimiser's own
    bytes, no binding line). Raises :class:`ValueError` for a damaged binding line.
    """
    if not data.startswith(BINDING_MAGIC + b" "):
        return None, data
    head, sep, state = data.partition(b"\n")
    parts = head.split(b" ", 2)
    if not sep or len(parts) != 3 or parts[1] != b"%d" % BINDING_VERSION:
        raise ValueError("damaged or unsupported binding line")
    try:
        binding = json.loads(parts[2])
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise ValueError("damaged binding line (not JSON)") from None
    if not isinstance(binding, dict):
        raise ValueError("damaged binding line (not an object)")
    return binding, state


def save_snapshot(path: Path, optimizer: Optimizer, owner: SnapshotOwner,
                  events: Sequence[Event]) -> None:
    """Write the optimiser's whole state atomically, bound to the journal's ``events``.

    Called right after the ask or tell it reflects was journaled.
    """
    state = optimizer.save()
    atomic_write(path, bind_snapshot(state, owner, optimizer.generation,
                                     bool(optimizer.pending), events))


# -- checks ------------------------------------------------------------------------------
def _binding_mismatch(binding: dict[str, Any], state: bytes, opt: Optimizer,
                      owner: SnapshotOwner, events: Sequence[Event]) -> str | None:
    """Why ``binding`` does not bind ``state`` to this journal (None if it does)."""
    theirs = (binding.get("participant"), binding.get("study"), binding.get("seed"))
    if theirs != (owner.participant, owner.study, owner.seed):
        return (f"it belongs to participant {theirs[0]} of study {theirs[1]} (seed {theirs[2]}),"
                f" not {owner.participant} of study {owner.study} (seed {owner.seed})")
    if binding.get("state_sha256") != _state_digest(state):
        return "its optimiser state does not match the checksum in its binding (damaged)"
    said = (binding.get("generation"), binding.get("pending"))
    if said != (opt.generation, bool(opt.pending)):
        return (f"its binding says {said[0]} generations told (pending {said[1]}) but the "
                f"optimiser in it has told {opt.generation} (pending {bool(opt.pending)})")
    journaled = populations_digest(events, opt.generation, bool(opt.pending))
    if journaled is None:
        return f"it is ahead of the journal (generation {opt.generation + int(opt.pending)})"
    if binding.get("populations_sha256") != journaled:
        return (f"its digest of generations 1–{opt.generation + int(opt.pending)} does not "
                "match the journal's populations and costs (a stale or foreign state)")
    return None


def _journal_mismatch(opt: Optimizer, progress: Progress, events: Sequence[Event]
                      ) -> str | None:
    """Why the optimiser in a snapshot disagrees with the journal (None if it agrees)."""
    told = sum(1 for g in progress.generations.values() if g.told)
    if opt.generation > told or opt.generation + int(opt.pending) > len(progress.generations):
        return (f"it is ahead of the journal ({opt.generation} told, pending "
                f"{bool(opt.pending)}; the journal: {told} told, "
                f"{len(progress.generations)} asked)")
    if opt.pending:
        record = progress.generations[opt.generation + 1]
        if not _same_population(record.candidates, opt.ask()):  # ask: the pending ones
            return (f"its pending population is not generation {record.generation}'s as "
                    "journaled")
    elif opt.generation > 0:
        told_events = [e for e in events if e["event"] == EventName.generation_told
                       and e["generation"] == opt.generation]
        if not told_events or ([float(x) for x in opt.mean] != list(told_events[-1]["mean"])
                               or float(opt.sigma) != told_events[-1]["sigma"]):
            return (f"its mean and σ after generation {opt.generation} are not the "
                    "journaled ones")
    return None


def _same_population(journaled: list[dict[str, Any]], candidates: Sequence[Any]) -> bool:
    expected = np.array([c["sampled"] for c in journaled], dtype=float)
    asked = np.array([c.sampled for c in candidates], dtype=float)
    return expected.shape == asked.shape and bool(np.array_equal(expected, asked))


def _load_snapshot(path: Path, owner: SnapshotOwner, events: Sequence[Event],
                   progress: Progress) -> tuple[Optimizer | None, str | None]:
    """The snapshot's optimiser if it may be used, else (None, why not)."""
    if not path.exists():
        return None, None
    try:
        binding, state = unbind_snapshot(path.read_bytes())
        opt = Optimizer.load(state)
        reason = (None if binding is None
                  else _binding_mismatch(binding, state, opt, owner, events))
        reason = reason or _journal_mismatch(opt, progress, events)
    except Exception as exc:  # a damaged snapshot is never fatal: the journal rebuilds it
        return None, f"it is unreadable ({exc})"
    return (None, reason) if reason else (opt, None)


# -- restore -------------------------------------------------------------------------------
def _replay(opt: Optimizer, progress: Progress) -> Optimizer:
    """Ask and tell ``opt`` every journaled generation it has not told yet."""
    for g in sorted(progress.generations):
        record = progress.generations[g]
        if g <= opt.generation:
            continue
        if not _same_population(record.candidates, opt.ask()):  # idempotent if pending
            raise _Mismatch(g)
        if record.told:
            costs = progress.generation_costs(g)
            opt.tell([costs[i] for i in range(len(record.candidates))])
    return opt


def restore_optimizer(settings: OptimizerSettings, owner: SnapshotOwner, snapshot: Path,
                      events: Sequence[Event]) -> RestoredOptimizer:
    """The optimiser as the journal's ``events`` say it is now (asked/told up to the last).

    A snapshot that does not match the journal is rejected with one logged line (the
    reason is also returned, for the journal) and the optimiser is rebuilt from the seed.
    Raises :class:`UserError` if even the rebuilt optimiser does not reproduce the
    journaled populations (the optimizer config or the software changed).
    """
    progress = progress_from_events(list(events))
    opt, rejected = _load_snapshot(snapshot, owner, events, progress)
    if opt is not None:
        try:
            return RestoredOptimizer(_replay(opt, progress))
        except _Mismatch as bad:
            rejected = f"it does not reproduce generation {bad}'s journaled candidates"
    if rejected is not None:
        log.warning("optimiser snapshot %s rejected: %s; rebuilding the optimiser from the "
                    "journal", snapshot, rejected)
    try:
        return RestoredOptimizer(_replay(make_optimizer(settings, owner.seed), progress),
                                 rejected)
    except _Mismatch as bad:
        raise UserError(
            f"the optimiser does not reproduce generation {bad}'s journaled candidates "
            "(was the optimizer config or the software changed?); refusing to continue"
        ) from None
