"""The protocol compiles to a plan with stable ids, durations and a seeded order."""

from hilo_protocol.config.schema import Condition, ProtocolConfig
from hilo_protocol.day_plan import StepKind, compile_day, first_generation


def paper() -> ProtocolConfig:
    return ProtocolConfig(name="hilo-gait-training")


def test_paper_day_has_the_papers_structure() -> None:
    plan = compile_day(paper(), "S1", 1, popsize=7)
    ids = [s.id for s in plan.steps]
    trials = [s for s in plan.steps if s.phase == "optimisation" and s.kind == StepKind.TRIAL]
    assert len(trials) == 35
    assert {s.generation for s in trials} == {1, 2, 3, 4, 5}
    assert all(s.duration_s == 60 and s.discard_s == 15 for s in trials)
    assert ids[:3] == ["d1/familiarisation", "d1/familiarisation/break", "d1/bout1/trial1"]
    assert "d1/bout5/break" in ids
    validation = [s for s in plan.steps if s.phase == "validation" and s.is_trial]
    assert len(validation) == 12 and all(s.duration_s == 180 for s in validation)
    assert ids[-1] == "d1/final/no_assistance"
    assert len(set(ids)) == len(ids)


def test_day_two_continues_generations() -> None:
    assert first_generation(paper(), 2) == 6
    plan = compile_day(paper(), "S1", 2, popsize=7)
    gens = sorted({s.generation for s in plan.steps if s.generation})
    assert gens == [6, 7, 8, 9, 10]


def test_validation_order_is_seeded_and_varies() -> None:
    a = compile_day(paper(), "S1", 1, 7).validation_order
    assert a == compile_day(paper(), "S1", 1, 7).validation_order
    assert all(sorted(r) == sorted(Condition) for r in a)
    others = {compile_day(paper(), p, d, 7).validation_order
              for p in ("S1", "S2", "S3") for d in (1, 2)}
    assert len(others) > 1


def test_unrandomised_validation_keeps_the_listed_order() -> None:
    proto = paper()
    proto.validation.randomise = False
    order = compile_day(proto, "S1", 1, 7).validation_order
    assert all(list(r) == list(proto.validation.conditions) for r in order)
