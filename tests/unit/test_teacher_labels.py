"""The oracle's labels for decisions someone else took (DAgger): an event labelled once, or kept
pending until the student recovers or it leaves the actor's history."""

from __future__ import annotations

from agentic_exec.contract import ExecutionMode, OracleFacts
from sim_worker.teacher import OracleLabeller

E, RETRY = ExecutionMode.EXECUTE, ExecutionMode.RETRY


def _labels(pending: bool, executed: list[ExecutionMode], window: int = 20) -> list[ExecutionMode]:
    """A miss between the first and the second decision (every 5 nominal steps), then nothing."""
    labeller = OracleLabeller(pending=pending, window=window)
    out = []
    for i, mode in enumerate(executed):
        facts = OracleFacts(misses=0 if i == 0 else 1, subgoals=1)
        out.append(labeller.label(facts, mode, nominal_step=5 * (i + 1)))
    return out


def test_the_teachers_own_memory_labels_an_event_once():
    assert _labels(False, [E, E, E, E]) == [E, RETRY, E, E]


def test_a_pending_event_is_labelled_until_the_student_recovers():
    assert _labels(True, [E, E, E, RETRY, E, E]) == [E, RETRY, RETRY, RETRY, E, E]


def test_a_pending_event_is_forgotten_once_it_leaves_the_history():
    # window 10 nominal steps: pending from step 10, forgotten at step 20
    assert _labels(True, [E, E, E, E, E], window=10) == [E, RETRY, RETRY, E, E]


def test_the_live_oracle_and_the_labeller_agree_on_the_oracles_own_choices():
    """Following its own labels, the pending labeller is the oracle itself."""
    labeller = OracleLabeller(pending=True, window=20)
    from agentic_exec.method.oracle import OraclePolicy

    live = OraclePolicy()
    state = live.new_state()
    sequence = [OracleFacts(), OracleFacts(misses=1), OracleFacts(misses=1, drops=1), OracleFacts(misses=1, drops=1),
                OracleFacts(misses=1, drops=1, still_steps=40), OracleFacts(misses=2, drops=1)]  # fmt: skip
    for i, facts in enumerate(sequence):
        mode, _, _ = live.act(None, False, None, state, oracle=facts)
        assert labeller.label(facts, mode, 5 * (i + 1)) is mode


def test_a_teacher_that_rolls_back_after_pushes_labels_the_push_as_it_would_have():
    from agentic_exec.method.oracle import OracleConfig

    pushing, over = OracleFacts(disturbed_steps=3, disturbed=True), OracleFacts(disturbed_steps=5)
    pushed = [OracleFacts(), pushing, over, over]
    cases = {(False, False): [E, E, E, E], (True, False): [E, E, RETRY, E], (True, True): [E, E, RETRY, RETRY]}
    for (after_push, pending), expected in cases.items():  # pending: the student never rolled back
        labeller = OracleLabeller(pending=pending, window=20, oracle=OracleConfig(after_push=after_push))
        assert [labeller.label(f, E, 5 * (i + 1)) for i, f in enumerate(pushed)] == expected
