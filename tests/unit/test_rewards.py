"""The agentic policy's rewards (agentic_exec/method/rewards.py): the table, outcomes, flags."""

from __future__ import annotations

import numpy as np
import pytest

from agentic_exec.contract import EndReason, ExecutionMode
from agentic_exec.method.ppo import compute_gae
from agentic_exec.method.rewards import Outcome, RewardConfig, episode_outcome, episode_return, episode_rewards

E, R, P, X = (int(m) for m in ExecutionMode)  # EXECUTE, RETRY, REPAIR, RESET


def test_the_method_constants():
    cfg = RewardConfig()
    assert (cfg.success, cfg.failure, cfg.time_penalty) == (1.0, -1.0, -0.02)
    assert [cfg.mode_cost(m) for m in ExecutionMode] == [0.0, -0.1, -0.3, -0.5]
    np.testing.assert_allclose(cfg.table(), [-0.02, -0.12, -0.32, -0.52])


def test_success_adds_the_outcome_to_the_last_decision_only():
    out = episode_rewards([E, R, P, E], "success")
    np.testing.assert_allclose(out.rewards, [-0.02, -0.12, -0.32, -0.02 + 1.0])
    assert out.terminated.tolist() == [False, False, False, True]
    assert not out.truncated.any()


def test_failure_and_timeout_are_terminal_failures():
    for outcome in (Outcome.FAILURE, Outcome.TIMEOUT):
        out = episode_rewards([E, E, R], outcome)
        np.testing.assert_allclose(out.rewards, [-0.02, -0.02, -0.12 - 1.0])
        assert out.terminated.tolist() == [False, False, True] and not out.truncated.any()


def test_reset_pays_its_cost_and_the_failure():
    out = episode_rewards([E, P, X], "reset")
    np.testing.assert_allclose(out.rewards, [-0.02, -0.32, -0.02 - 0.5 - 1.0])
    assert out.terminated[-1] and not out.truncated.any()
    # a RESET is never a cheaper way out than failing at the same decision
    assert episode_return([E, X], "reset") < episode_return([E, E], "failure")


def test_a_cut_episode_adds_nothing_and_is_truncated():
    out = episode_rewards([E, R], "cut")
    np.testing.assert_allclose(out.rewards, [-0.02, -0.12])
    assert out.truncated.tolist() == [False, True] and not out.terminated.any()


def test_timeout_is_not_bootstrapped_but_a_cut_is():
    # one value estimate everywhere; the bootstrap value must matter only for the cut episode
    for outcome, uses_bootstrap in ((Outcome.TIMEOUT, False), (Outcome.CUT, True)):
        out = episode_rewards([E, E], outcome)
        values = np.full(2, -0.5)
        low = compute_gae(out.rewards, values, out.terminated, out.truncated, np.full(2, -5.0), 0.99, 0.95)[1]
        high = compute_gae(out.rewards, values, out.terminated, out.truncated, np.full(2, 5.0), 0.99, 0.95)[1]
        assert (not np.allclose(low, high)) == uses_bootstrap
    returns = compute_gae(*_flags([E, E], "timeout"), np.full(2, np.nan), 1.0, 1.0)[1]
    np.testing.assert_allclose(returns, [-0.02 - 0.02 - 1.0, -0.02 - 1.0])  # no NaN: never read


def _flags(modes, outcome):
    out = episode_rewards(modes, outcome)
    return out.rewards, np.zeros(len(modes)), out.terminated, out.truncated


def test_episode_return_sums_the_rewards():
    assert episode_return([E] * 50, "success") == pytest.approx(1.0 - 50 * 0.02)
    assert episode_return([E, R, P], "cut", RewardConfig(time_penalty=0.0)) == pytest.approx(-0.4)


@pytest.mark.parametrize(
    ("modes", "outcome", "message"),
    [
        ([], "success", "at least one decision"),
        ([E, 4], "success", "modes must be in"),
        ([E, X, E], "reset", "only be the last"),
        ([X, X], "reset", "only be the last"),
        ([E, X], "failure", "RESET <=> 'reset'"),
        ([E, E], "reset", "RESET <=> 'reset'"),
        ([E], "truncated", "is not a valid Outcome"),
    ],
)
def test_inconsistent_episodes_are_refused(modes, outcome, message):
    with pytest.raises(ValueError, match=message):
        episode_rewards(modes, outcome)


def test_the_config_is_validated():
    with pytest.raises(ValueError, match="retry_cost=0.1 must be <= 0"):
        RewardConfig(retry_cost=0.1)
    with pytest.raises(ValueError, match="must exceed failure"):
        RewardConfig(success=-1.0)


def test_how_an_episode_ended_is_its_outcome_and_the_trainer_says_what_a_timeout_is():
    for timeout, budget in (("bootstrap", Outcome.CUT), ("failure", Outcome.TIMEOUT)):
        assert episode_outcome(EndReason.BUDGET, False, E, timeout) is budget
        assert episode_outcome(EndReason.SUCCESS, True, E, timeout) is Outcome.SUCCESS
        assert episode_outcome(EndReason.RESET, False, X, timeout) is Outcome.RESET
        assert episode_outcome(EndReason.RESET, False, E, timeout) is Outcome.FAILURE  # no RESET: a failure
