"""The packaged optimiser contract suite (hilo_protocol.testing.optimizer) on every
registered optimiser, in the configurations the shipped configs use and a few more."""

from __future__ import annotations

from hilo_protocol.optimizer import OptimizerSettings, available_optimizers
from hilo_protocol.testing.optimizer import OptimizerContract


class TestCMAESPaper(OptimizerContract):
    """optimizer=cmaes as shipped: the paper's learning rates."""

    settings = OptimizerSettings(name="cmaes", preset="paper")


class TestCMAESPycma(OptimizerContract):
    """pycma's own defaults."""

    settings = OptimizerSettings(name="cmaes", preset="pycma")


class TestCMAESPycmaMirrored(OptimizerContract):
    """A population of 4: pycma mirrors samples (and keys them by hashes), restored in a
    fresh process after every number of generations."""

    settings = OptimizerSettings(name="cmaes", preset="pycma", popsize=4)
    process_cases = tuple((seed, stop) for seed in (1, 2, 3) for stop in range(7))


class TestCMAESNoise(OptimizerContract):
    """optimizer=pycma_noise as shipped."""

    settings = OptimizerSettings(name="cmaes_noise", preset="pycma", reevaluations=1)


class TestCMAESNoisePaperThreeReevaluations(OptimizerContract):
    """The paper's rates, a population of 8 of which 3 re-evaluate."""

    settings = OptimizerSettings(name="cmaes_noise", preset="paper", popsize=8,
                                 reevaluations=3)


class TestTPE(OptimizerContract):
    """optimizer=tpe as shipped."""

    settings = OptimizerSettings(name="tpe", startup_trials=7)


class TestTPEEarlyModel(OptimizerContract):
    """The model after 3 random trials (inside the first generation)."""

    settings = OptimizerSettings(name="tpe", startup_trials=3)


class TestSurrogate(OptimizerContract):
    """optimizer=surrogate, the recommended one, as shipped."""

    settings = OptimizerSettings(name="surrogate")


class TestSurrogateEarlyModel(OptimizerContract):
    """The model recommending after 2 generations, within the suite's runs."""

    settings = OptimizerSettings(name="surrogate", surrogate_after=2)


def test_every_registered_optimiser_runs_the_contract() -> None:
    covered = {cls.settings.name for cls in OptimizerContract.__subclasses__()}
    assert covered - {TestLabRandomSearch.settings.name} == set(available_optimizers())


class TestLabRandomSearch(OptimizerContract):
    """An optimiser of a lab's own, written from scratch on the seam (only ask, tell,
    generation, pending, mean, save and _restore; the base's sigma, covariance and
    learning rates): tests/lab_random_search.py."""

    settings = OptimizerSettings(name="labrandom")
    factory = "tests.lab_random_search:RandomSearch"
    loader = "tests.lab_random_search:RandomSearch.load"
