"""The coordinator's telemetry intake: when the stream of an agent tells that a step's telemetry
is not coming, and that batches past the decoding horizon wait as bytes and are not lost. These
are the cases a restarted coordinator meets: an agent's newest batches first, then the kept ones
sent again from the first step needed on."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from comms.messages import Telemetry, TelemetryBatch, decode, encode, encode_batch
from comms.transport import TELEMETRY_MAX_BYTES
from deploy.runtime.coordinator import TelemetryIntake

NAMES = ["ugv-0", "ugv-1"]
FAR = 10**9  # a horizon that sets nothing aside


def _batch(agent: str, steps: list[int]) -> tuple[TelemetryBatch, bytes]:
    payload = encode_batch(agent, [encode(Telemetry(agent, s, plan_s=s / 8)) for s in steps])
    return decode(payload, TelemetryBatch, TELEMETRY_MAX_BYTES), payload


def _take(intake: TelemetryIntake, agent: str, steps: list[int], logged=0, horizon=FAR) -> None:
    intake.take(*_batch(agent, steps), logged, horizon)


def test_a_later_step_tells_a_missing_one_is_not_coming():
    intake = TelemetryIntake(NAMES, first_step=0)
    _take(intake, "ugv-0", list(range(8)))
    _take(intake, "ugv-1", [0, 1, 2, 3])
    assert intake.complete(3) and not intake.complete(4)
    assert not intake.not_coming(4)  # ugv-1 has said nothing past 3
    _take(intake, "ugv-1", [6, 7])  # the world went on without it at steps 4 and 5
    assert intake.not_coming(4) and intake.not_coming(5)
    assert intake.complete(6) and not intake.not_coming(8)


def test_a_restarted_coordinator_waits_for_the_kept_telemetry_sent_again():
    """Recorded up to tick 600: the first step needed is 600. ugv-1's newest batch comes before
    its kept ones: it does not tell that 600..699 are not coming (the rule that took the latest
    step heard of, always, gave them up here)."""
    intake = TelemetryIntake(NAMES, first_step=600)
    _take(intake, "ugv-0", list(range(600, 608)))
    _take(intake, "ugv-1", list(range(700, 708)))
    assert not intake.not_coming(600) and not intake.not_coming(650)
    _take(intake, "ugv-1", list(range(600, 608)))  # the kept ones, sent again from 600 on
    assert intake.complete(600) and not intake.not_coming(650)
    for first in range(608, 708, 8):
        _take(intake, "ugv-1", list(range(first, first + 8)))
    assert "ugv-1" in intake.steps[650] and not intake.complete(650)
    assert not intake.not_coming(650)  # ugv-0 has said nothing past 607
    _take(intake, "ugv-0", [640])  # ugv-0 took no step from 608 to 639
    assert intake.not_coming(620) and not intake.complete(620)
    assert not intake.not_coming(650)
    assert all(list(intake.steps[s]) == ["ugv-1"] for s in range(700, 708))  # had twice, kept once


def test_a_stream_that_goes_back_tells_only_what_it_sent_again():
    """An agent restarted from its checkpoint sends again from there: the latest step heard of is
    lower again, and tells nothing of the steps after it until they come once more."""
    intake = TelemetryIntake(NAMES, first_step=0)
    _take(intake, "ugv-0", list(range(0, 50)))
    _take(intake, "ugv-1", list(range(0, 20)) + list(range(22, 30)))  # 20, 21 not taken
    assert intake.not_coming(20) and intake.not_coming(21)
    _take(intake, "ugv-1", [15, 16])  # restarted from its checkpoint of step 15
    assert not intake.not_coming(20) and not intake.not_coming(21)
    _take(intake, "ugv-1", [17, 18, 19, 22])  # it did not take 20 and 21 this time either
    assert intake.not_coming(20) and intake.not_coming(21) and not intake.not_coming(30)


def test_batches_past_the_horizon_wait_as_bytes_until_it_reaches_them():
    intake = TelemetryIntake(NAMES, first_step=0)
    _take(intake, "ugv-0", list(range(100, 108)), logged=0, horizon=64)
    _take(intake, "ugv-0", list(range(0, 8)), logged=0, horizon=64)
    assert intake.complete(0) is False and "ugv-0" in intake.steps[0]
    assert not any(s in intake.steps for s in range(100, 108))
    intake.release(logged=40, horizon=104)
    got = intake.steps[107]["ugv-0"]
    assert (got.agent, got.tick, got.plan_s) == ("ugv-0", 107, 107 / 8)
    assert intake._later == []


def test_steps_before_the_last_recorded_are_not_kept():
    intake = TelemetryIntake(NAMES, first_step=0)
    _take(intake, "ugv-0", [3, 4, 5, 6], logged=5)
    assert sorted(intake.steps) == [5, 6]
    intake.drop_before(6)
    assert sorted(intake.steps) == [6]
    assert [t.tick for t in intake.pop(6).values()] == [6]
    assert intake.pop(6) == {} and intake.steps == {}


@settings(max_examples=200, deadline=None)
@given(
    steps=st.integers(10, 120),
    first=st.integers(0, 60),
    skipped=st.sets(st.integers(0, 119), max_size=20),
    early=st.integers(0, 3),
    size=st.integers(1, 9),
    horizon_ahead=st.sampled_from([4, 16, 64, FAR]),
)
def test_no_step_sent_is_ever_given_up_on(steps, first, skipped, early, size, horizon_ahead):
    """One agent's steps first..steps-1 (less the ones the world went on without), in batches of
    `size`; a restarted coordinator hears `early` of its newest batches first, then all of them
    again, and records a step as soon as it is complete or not coming. Every step sent is
    recorded with its telemetry, and none waits once the stream has passed it (the world's
    report a few ticks on tells the coordinator that the steps after the last are not coming)."""
    first = min(first, steps - 1)
    taken = [s for s in range(first, steps) if s not in skipped]
    if not taken:
        return
    batches = [taken[i : i + size] for i in range(0, len(taken), size)]
    order = batches[len(batches) - early :] + batches if early else batches
    intake = TelemetryIntake(["ugv-0"], first_step=first)
    logged = first  # the next step to record is `logged`
    recorded: list[int] = []

    def record() -> None:
        nonlocal logged
        while logged < steps and (intake.complete(logged) or intake.not_coming(logged)):
            if intake.complete(logged):
                recorded.append(logged)
            else:
                assert logged in skipped, f"gave up on step {logged}, which was sent"
            intake.pop(logged)
            logged += 1
            intake.release(logged, logged + horizon_ahead)

    for batch in order:
        intake.take(*_batch("ugv-0", batch), logged, logged + horizon_ahead)
        record()
    assert recorded == [s for s in taken if s < logged]
    if taken[0] == first:
        assert logged == taken[-1] + 1  # everything sent is recorded, and nothing waits
    else:  # a stream that never reached back to the first step needed tells nothing: the
        assert logged == first  # coordinator's grace gives up on it
