"""The protocol compiles to a plan with stable ids, durations and a seeded order."""

from pathlib import Path

import pytest

from hilo_protocol import day_plan, drivers
from hilo_protocol.config.schema import Condition, Phase, ProtocolConfig
from hilo_protocol.day_plan import (
    PHASE_COMPILERS,
    DayContext,
    Step,
    StepKind,
    compile_day,
    first_generation,
    phase_compiler,
    validation_order,
)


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


def test_a_day_is_each_phase_compiled_in_the_protocols_order() -> None:
    assert set(PHASE_COMPILERS) == set(Phase)
    for sequence in ([Phase.familiarisation, Phase.optimisation, Phase.validation, Phase.final],
                     [Phase.final, Phase.validation, Phase.optimisation]):
        protocol = ProtocolConfig(name="hilo-gait-training", sequence=sequence)
        for day in (1, 2):
            ctx = DayContext(protocol, day, 7, validation_order(protocol, "S1", day))
            steps = [s for phase in sequence for s in PHASE_COMPILERS[phase](ctx)]
            assert compile_day(protocol, "S1", day, popsize=7).steps == tuple(steps)
    other_day = max(paper().familiarisation.days) + 1
    assert PHASE_COMPILERS[Phase.familiarisation](DayContext(paper(), other_day, 7, ())) == []


def test_a_phase_has_one_compiler() -> None:
    with pytest.raises(ValueError, match="optimisation has two compilers"):
        phase_compiler(Phase.optimisation)(lambda ctx: [])
    assert PHASE_COMPILERS[Phase.optimisation] is day_plan.optimisation_steps


def test_the_engine_runs_the_plan_its_phase_compilers_make(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A phase compiled differently (here: two final trials, a break between) is run
    as planned, with no other change to the engine."""
    from hilo_protocol.engine.session import run_session
    from hilo_protocol.storage.journal import read_journal
    from tests.test_engine import app_for

    def two_finals(ctx: DayContext) -> list[Step]:
        fin, d = ctx.protocol.final, ctx.prefix
        trial = Step(f"{d}/final/first", ctx.day, StepKind.TRIAL, Phase.final, fin.trial_s,
                     fin.discard_s, condition=fin.condition)
        rest = Step(f"{d}/final/break", ctx.day, StepKind.BREAK, Phase.final, 30.0)
        return [trial, rest, Step(f"{d}/final/second", *[getattr(trial, f) for f in (
            "day", "kind", "phase", "duration_s", "discard_s", "condition")])]

    monkeypatch.setitem(drivers.BUILTIN_DRIVERS, "fake", "tests.fakes:FakeExoskeleton")
    monkeypatch.setitem(PHASE_COMPILERS, Phase.final, two_finals)
    assert run_session(app_for(tmp_path, "day=1", "record=false")) == 0
    events = read_journal(tmp_path / "quick" / "S1" / "journal.jsonl").events
    ended = [(e["event"], e["step"]) for e in events if e["event"] in (
        "trial_completed", "break_completed") and "/final/" in e["step"]]
    assert ended == [("trial_completed", "d1/final/first"), ("break_completed", "d1/final/break"),
                     ("trial_completed", "d1/final/second")]
    assert events[-1]["event"] == "session_ended"
