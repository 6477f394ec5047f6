"""The optimiser contract suite: the ask/tell seam's promises, checked on any optimiser.

The contract is :class:`hilo_protocol.optimizer.base.Optimizer`'s: asking again before a
tell returns the same population; a tell before an ask, a second tell, or bad costs
(wrong length, not finite, not numbers) raise :class:`ValueError` and leave no trace;
every applied stiffness and the mean stay within the bounds; the same seed gives the same
asks whatever numpy's and Python's global random states are, and the optimiser never
touches them; a snapshot (:meth:`Optimizer.save`) taken at any point continues bit for
bit, in this process and in a fresh one with another hash seed (as when a study resumes
the next day); a damaged snapshot is refused with a :class:`ValueError` saying so.

The repository's ``tests/test_optimizer_contract.py`` runs it on every registered
optimiser. A lab checks its own settings, or its own optimiser, with a subclass in a test
file of its own (pytest needed: ``pip install "hilo-protocol[conformance]"``)::

    # test_our_optimiser.py — run with: pytest test_our_optimiser.py
    from hilo_protocol.optimizer import OptimizerSettings
    from hilo_protocol.testing.optimizer import OptimizerContract

    class TestOurSettings(OptimizerContract):
        settings = OptimizerSettings(name="surrogate", popsize=8, upper=(300.0, 300.0))

An optimiser outside the registry also names how to build one and how to load its
snapshot, as ``"module:qualified.name"`` — importable in a fresh process, which is where
the suite restores a snapshot::

    class TestOurOptimiser(OptimizerContract):
        settings = OptimizerSettings(name="ours")
        factory = "our_lab.optimiser:OurOptimiser"   # called as factory(settings, seed)
        loader = "our_lab.optimiser:OurOptimiser.load"  # called as loader(snapshot_bytes)
"""

from __future__ import annotations

import importlib
import json
import math
import os
import random
import subprocess
import sys
from collections.abc import Callable, Sequence
from typing import Any, cast

import numpy as np
import pytest

from hilo_protocol.optimizer.base import Candidate, Optimizer, OptimizerSettings

__all__ = ["OptimizerContract", "resolve"]

#: Bad cost vectors for a population of ``n``, by what is wrong with them.
BAD_COSTS: dict[str, Callable[[int], object]] = {
    "one_short": lambda n: [1.0] * (n - 1),
    "one_more": lambda n: [1.0] * (n + 1),
    "empty": lambda n: [],
    "nan": lambda n: [1.0] * (n - 1) + [math.nan],
    "inf": lambda n: [1.0] * (n - 1) + [math.inf],
    "minus_inf": lambda n: [1.0] * (n - 1) + [-math.inf],
    "a_string": lambda n: [1.0] * (n - 1) + ["1.0"],
    "a_none": lambda n: [1.0] * (n - 1) + [None],
    "a_bool": lambda n: [1.0] * (n - 1) + [True],
    "none": lambda n: None,
}

#: Cost functions of the applied stiffness that push the search into a corner or a bound.
PUSHES: dict[str, Callable[[np.ndarray, float], float]] = {
    "down": lambda a, r: float(np.sum(a)),
    "up": lambda a, r: -float(np.sum(a)),
    "corner": lambda a, r: float(abs(a[0] - a.max()) + a[-1]),
    "random": lambda a, r: float(r),
}

#: What a fresh process runs: build from the seed or load a snapshot, then ask and tell.
_CHILD = """
import json, sys
from hilo_protocol.optimizer import OptimizerSettings
from hilo_protocol.testing.optimizer import observe, resolve
jobs = json.loads(sys.argv[1])
out = []
for job in jobs:
    if job["snapshot"]:
        opt = resolve(job["loader"])(open(job["snapshot"], "rb").read())
    else:
        opt = resolve(job["factory"])(OptimizerSettings(**job["settings"]), job["seed"])
    out.append(observe(opt, job["costs"]))
print(json.dumps(out))
"""


def resolve(target: str) -> Callable[..., Any]:
    """The callable named ``"module:qualified.name"`` (e.g. ``"pkg.mod:Class.load"``)."""
    module_name, _, qualname = target.partition(":")
    obj: Any = importlib.import_module(module_name)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


def state(opt: Optimizer) -> tuple[object, ...]:
    """Everything the engine reads from an optimiser between generations, exactly."""
    return (opt.generation, opt.pending, opt.mean.tobytes(), opt.sigma,
            opt.covariance.tobytes(), np.asarray(opt.recommendation).tobytes(),
            json.dumps(opt.status(), sort_keys=True))


def run(opt: Optimizer, costs: Sequence[Sequence[float]]) -> list[list[Candidate]]:
    """Ask and tell one generation per cost list; the populations asked."""
    populations = []
    for gen_costs in costs:
        populations.append(opt.ask())
        opt.tell(gen_costs)
    return populations


def trajectory(opt: Optimizer, costs: Sequence[Sequence[float]], start: int) -> list[object]:
    """Everything observable from generation ``start`` on, then one more ask."""
    out: list[object] = []
    for gen_costs in costs[start:]:
        out.append(opt.ask())
        opt.tell(gen_costs)
        out.append(state(opt))
    out.append(opt.ask())
    return out


def observe(opt: Optimizer, costs: Sequence[Sequence[float]]) -> list[object]:
    """:func:`trajectory` from here on, as JSON (floats exactly: JSON keeps their repr)."""
    out: list[object] = []
    for gen_costs in costs:
        out.append([[list(c.sampled), list(c.applied)] for c in opt.ask()])
        opt.tell(gen_costs)
        out.append([opt.generation, list(map(float, opt.mean)), float(opt.sigma),
                    np.asarray(opt.covariance, dtype=float).tolist(),
                    list(map(float, opt.recommendation)), opt.status()])
    out.append([[list(c.sampled), list(c.applied)] for c in opt.ask()])
    return out


def random_costs(seed: int, generations: int, popsize: int) -> list[list[float]]:
    """``generations`` cost vectors of ``popsize`` normal draws (×10) from ``seed``."""
    rng = np.random.default_rng(seed)
    return [list(map(float, rng.normal(size=popsize) * 10.0)) for _ in range(generations)]


class OptimizerContract:
    """Subclass with ``settings``; every ``test_*`` here then runs for that optimiser."""

    #: The optimiser and its settings (``settings.name`` picks it from the registry).
    settings: OptimizerSettings = OptimizerSettings()
    #: ``"module:name"`` of ``factory(settings, seed) -> Optimizer``.
    factory: str = "hilo_protocol.optimizer.base:make_optimizer"
    #: ``"module:name"`` of ``loader(snapshot: bytes) -> Optimizer``.
    loader: str = "hilo_protocol.optimizer.base:Optimizer.load"
    #: Generations the snapshot and determinism checks run.
    generations: int = 6
    #: (seed, generations told) of each snapshot restored in a fresh process.
    process_cases: tuple[tuple[int, int], ...] = ((1, 0), (2, 3), (3, 1))

    def make(self, seed: int) -> Optimizer:
        """A fresh optimiser drawing from ``seed``."""
        return resolve(self.factory)(self.settings, seed)

    def load(self, data: bytes) -> Optimizer:
        """An optimiser restored from snapshot bytes."""
        return resolve(self.loader)(data)

    def costs(self, seed: int, generations: int | None = None) -> list[list[float]]:
        """Random costs for the settings' population size."""
        return random_costs(seed, generations or self.generations, self.settings.popsize)

    # -- ask and tell -------------------------------------------------------------------
    def test_a_fresh_optimiser_asks_its_first_generation(self) -> None:
        s = self.settings
        opt = self.make(0)
        assert (opt.generation, opt.pending) == (0, False)
        population = opt.ask()
        assert opt.pending and [c.index for c in population] == list(range(s.popsize))
        assert all(c.generation == 1 for c in population)
        assert all(len(c.sampled) == len(c.applied) == s.dimension for c in population)

    def test_asking_again_before_tell_returns_the_same_population(self) -> None:
        opt = self.make(1)
        first = opt.ask()
        assert opt.pending and opt.ask() == first and len(first) == self.settings.popsize
        opt.tell([float(i) for i in range(len(first))])
        assert not opt.pending and opt.generation == 1
        second = opt.ask()
        assert second == opt.ask() and second != first
        assert all(c.generation == 2 for c in second)

    def test_a_tell_before_ask_and_a_second_tell_are_refused(self) -> None:
        n = self.settings.popsize
        opt = self.make(0)
        with pytest.raises(ValueError, match="ask"):
            opt.tell([1.0] * n)
        opt.ask()
        opt.tell([float(i) for i in range(n)])
        with pytest.raises(ValueError, match="ask"):
            opt.tell([float(i) for i in range(n)])
        assert opt.generation == 1 and not opt.pending

    @pytest.mark.parametrize("bad", sorted(BAD_COSTS))
    def test_bad_costs_are_refused_and_leave_no_trace(self, bad: str) -> None:
        good = self.costs(5, 4)
        reference = self.make(2)
        run(reference, good[:1])
        expected = trajectory(reference, good, 1)

        opt = self.make(2)
        run(opt, good[:1])
        population = opt.ask()
        before = (state(opt), opt.learning_rates())
        with pytest.raises(ValueError):
            opt.tell(BAD_COSTS[bad](self.settings.popsize))  # type: ignore[arg-type]
        assert (state(opt), opt.learning_rates()) == before and opt.ask() == population
        assert trajectory(opt, good, 1) == expected  # the refused tell left no trace

    def test_numpy_costs_are_accepted(self) -> None:
        opt = self.make(0)
        opt.ask()
        opt.tell(np.arange(self.settings.popsize, dtype=np.float32))  # type: ignore[arg-type]
        assert opt.generation == 1

    @pytest.mark.parametrize("push", sorted(PUSHES))
    def test_applied_stiffness_and_mean_stay_within_the_bounds(self, push: str) -> None:
        s = self.settings
        lo, hi = np.array(s.lower), np.array(s.upper)
        noise = np.random.default_rng(len(push)).normal(size=s.popsize * 8)
        opt = self.make(4)
        for g in range(8):
            population = opt.ask()
            for c in population:
                assert np.all(lo <= c.applied) and np.all(np.array(c.applied) <= hi), c
            opt.tell([PUSHES[push](np.array(c.applied), noise[s.popsize * g + c.index])
                      for c in population])
            for point in (opt.mean, opt.recommendation):
                assert np.all(lo <= point) and np.all(point <= hi), point
            assert np.all(np.isfinite(opt.covariance)) and opt.sigma > 0

    def test_status_and_learning_rates_are_journalable(self) -> None:
        opt = self.make(3)
        for gen_costs in self.costs(4, 3):
            opt.ask()
            opt.tell(gen_costs)
            status = opt.status()
            assert json.loads(json.dumps(status)) == status
            assert all(isinstance(v, float | str) for v in status.values())
        rates = opt.learning_rates()
        assert json.loads(json.dumps(rates)) == rates

    # -- seeds and the global random states ---------------------------------------------
    def test_same_seed_same_asks_whatever_the_global_random_state(self) -> None:
        costs = self.costs(1)
        a, b = self.make(42), self.make(42)
        pops_a, pops_b = [], []
        for k, gen_costs in enumerate(costs):
            np.random.seed(k)  # disturb numpy's and Python's global states between calls
            random.seed(k)
            pops_a.append(a.ask())
            np.random.rand(3)
            random.random()
            a.tell(gen_costs)
            np.random.seed(12345)
            random.seed(12345)
            pops_b.append(b.ask())
            b.tell(gen_costs)
        assert pops_a == pops_b and state(a) == state(b)
        assert run(self.make(43), costs[:1])[0] != pops_a[0]  # another seed, other asks

    def test_ask_tell_save_and_load_leave_the_global_random_states_alone(self) -> None:
        np.random.seed(7)
        random.seed(7)
        # the legacy state: a tuple (name, keys, pos, has_gauss, cached_gaussian)
        before = cast(tuple[Any, ...], np.random.get_state())
        before_py = random.getstate()
        opt = self.make(3)
        run(opt, self.costs(2, 5))
        opt.ask()
        restored = self.load(opt.save())
        restored.tell(self.costs(3, 1)[0])
        self.load(restored.save()).ask()
        after = cast(tuple[Any, ...], np.random.get_state())
        assert np.array_equal(before[1], after[1]) and before[2:] == after[2:]
        assert random.getstate() == before_py

    # -- snapshots ------------------------------------------------------------------------
    @pytest.mark.parametrize("point", ["before_ask", "after_ask", "after_tell"])
    def test_a_snapshot_at_every_point_continues_bit_identically(self, point: str) -> None:
        costs = self.costs(11)
        costs[2] = [1.0] * self.settings.popsize  # ties, too
        expected = trajectory(self.make(9), costs, 0)
        for stop in range(self.generations + 1):
            if point == "after_tell" and stop == 0:
                continue
            opt = self.make(9)
            run(opt, costs[:stop])
            if point == "after_tell":
                state(opt)  # read what the engine reads after a tell, then save
            if point == "after_ask":
                opt.ask()
            restored = self.load(self.load(opt.save()).save())
            assert type(restored) is type(opt)
            assert (restored.generation, restored.pending) == (stop, point == "after_ask")
            assert restored.learning_rates() == opt.learning_rates()
            assert state(restored) == state(opt)
            assert trajectory(restored, costs, stop) == expected[2 * stop:], (stop, point)

    def test_a_snapshot_continues_bit_identically_in_a_fresh_process(self, tmp_path: Any
                                                                     ) -> None:
        """Saved here, loaded by ``python -c`` with another hash seed (pycma keys archives
        by hashes): the same asks and state as here; and a fresh run from the seed there
        is this process's run (the engine replays a day from the seed)."""
        jobs: list[dict[str, Any]] = []
        expected: list[object] = []
        for seed, stop in self.process_cases:
            costs = self.costs(seed, max(self.generations, stop + 1))
            opt = self.make(seed)
            run(opt, costs[:stop])
            opt.ask()  # save with a pending population
            snapshot = tmp_path / f"{seed}-{stop}.bin"
            snapshot.write_bytes(opt.save())
            jobs.append({"snapshot": str(snapshot), "loader": self.loader,
                         "costs": costs[stop:]})
            expected.append(observe(opt, costs[stop:]))
        settings = {k: getattr(self.settings, k) for k in self.settings.__dataclass_fields__}
        jobs.append({"snapshot": "", "factory": self.factory, "settings": settings,
                     "seed": 4, "costs": self.costs(4)})
        expected.append(observe(self.make(4), self.costs(4)))
        env = {**os.environ, "PYTHONHASHSEED": "12345",
               "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
        child = subprocess.run([sys.executable, "-W", "error", "-c", _CHILD, json.dumps(jobs)],
                               env=env, capture_output=True, text=True, timeout=300)
        assert child.returncode == 0, child.stderr[-3000:]
        assert json.loads(child.stdout) == json.loads(json.dumps(expected))

    @pytest.mark.parametrize("damage", ["truncated", "payload", "header", "empty"])
    def test_a_damaged_snapshot_is_refused(self, damage: str) -> None:
        opt = self.make(1)
        run(opt, self.costs(1, 2))
        opt.ask()
        data = opt.save()
        head, _, payload = data.partition(b"\n")
        damaged = {"truncated": data[: len(data) // 2],
                   "payload": head + b"\nnot a snapshot's payload",
                   "header": b"HILO-OPTIMIZER x " + payload,
                   "empty": b""}[damage]
        with pytest.raises(ValueError, match=r"damaged|not an optimiser snapshot"):
            self.load(damaged)
