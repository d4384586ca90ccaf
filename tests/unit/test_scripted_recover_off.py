"""The scripted expert without self-recovery (`recover=false`) on hand-built observations:
one attempt per subgoal, blind to a missed or dropped grasp until the next Reset.

Same reduced scene as test_scripted_expert.py (libero_spatial task 0: the black bowl and
the plate it goes on)."""

from __future__ import annotations

import numpy as np
import pytest

from services.action_server.backend import BackendError, create_backend
from services.backends.scripted.backend import ScriptedBackend
from services.backends.scripted.phases import Phase
from tests.unit.test_scripted_expert import (
    BOWL_AT,
    BOWL_BBOX,
    HOLDING_RIM,
    OPEN,
    PLATE_AT,
    PLATE_BBOX,
    TASK,
    act,
    observation,
    rim_grasp_point,
)


def expert(recover: bool) -> ScriptedBackend:
    backend = ScriptedBackend(noise=0.0, recover=recover)
    backend.reset("e", TASK, seed=1)
    return backend


def close_on_nothing(backend) -> tuple[np.ndarray, Phase]:
    """Close at the grasp point; the fingers meet without the bowl between them (it is 3 cm away)."""
    grasp = rim_grasp_point()
    _, phase = act(backend, observation(grasp + [0.0, 0.0, 0.004], OPEN, 0))
    assert phase is Phase.CLOSE
    act(backend, observation(grasp, 0.04, 1))  # closing
    act(backend, observation(grasp, 0.0, 2, bowl_pos=BOWL_AT + [0.03, 0.0, 0.0]))
    return act(backend, observation(grasp, 0.0, 3, bowl_pos=BOWL_AT + [0.03, 0.0, 0.0]))


def test_a_missed_grasp_goes_unnoticed_and_the_phantom_is_lifted():
    action, phase = close_on_nothing(expert(recover=True))
    assert phase is Phase.REOPEN and action[6] == -1.0  # the closed-loop expert notices

    backend = expert(recover=False)
    action, phase = close_on_nothing(backend)
    assert phase is Phase.LIFT and action[2] > 0.3 and action[6] == 1.0  # lifts nothing, fingers shut
    assert backend.debug_state("e")["commitment"].committed


def test_a_dropped_object_is_carried_on_as_if_held():
    for recover, expected in ((True, Phase.REOPEN), (False, Phase.TRANSPORT)):
        backend = expert(recover)
        grasp = rim_grasp_point()
        act(backend, observation(grasp + [0.0, 0.0, 0.004], OPEN, 0))  # CLOSE: commits
        act(backend, observation(grasp, HOLDING_RIM, 1))
        lifted = BOWL_AT + [0.0, 0.0, 0.10]
        _, phase = act(backend, observation(grasp + [0.0, 0.0, 0.10], HOLDING_RIM, 2, bowl_pos=lifted))
        assert phase is Phase.TRANSPORT
        # The bowl slipped out and lies back on the table; the fingers closed on nothing.
        action, phase = act(backend, observation(grasp + [0.0, 0.0, 0.10], 0.0, 3))
        assert phase is expected
        if not recover:
            assert action[0] > 0.5 and action[6] == 1.0  # still on its way to the plate (+x)


def test_after_the_phantom_is_released_it_holds_still_instead_of_regrasping():
    backend = expert(recover=False)
    close_on_nothing(backend)
    offset = rim_grasp_point() - BOWL_AT
    low = PLATE_AT + [0.0, 0.0, PLATE_BBOX[5] - BOWL_BBOX[2] + 0.01]  # where the phantom bowl would rest
    _, phase = act(backend, observation(low + offset, 0.0, 4, bowl_pos=BOWL_AT + [0.03, 0.0, 0.0]))
    assert phase is Phase.RELEASE
    assert backend.debug_state("e")["commitment"].believed_done == {0}

    # Fingers open again, the bowl still on the table: the closed-loop expert would approach it.
    action, phase = act(backend, observation(low + offset, OPEN, 5, bowl_pos=BOWL_AT + [0.03, 0.0, 0.0]))
    assert phase is Phase.RETREAT and np.allclose(action[:3], 0.0) and action[6] == -1.0
    _, phase = act(backend, observation(low + offset + [0, 0, 0.05], OPEN, 6, bowl_pos=BOWL_AT))
    assert phase is Phase.RETREAT

    # Only a restart (the Reset a rollback triggers) gives it a fresh attempt.
    backend.reset("e", TASK, seed=2)
    _, phase = act(backend, observation(low + offset + [0, 0, 0.05], OPEN, 7, bowl_pos=BOWL_AT))
    assert phase is Phase.APPROACH
    assert not backend.debug_state("e")["commitment"].believed_done


def test_no_replan_and_one_noise_draw_per_attempt():
    backend = ScriptedBackend(noise=0.01, recover=False)
    backend.reset("e", TASK, seed=3)
    grasp = rim_grasp_point()
    act(backend, observation(grasp, HOLDING_RIM, 0))
    draw = backend.debug_state("e")["plan"].noise
    act(backend, observation([-0.25, -0.05, 1.17], OPEN, 1))  # a jump back to reaching
    state = backend.debug_state("e")
    assert state["replans"] == 0 and state["plan"].noise is draw


def test_option_and_metadata():
    backend = create_backend("scripted", recover=False, noise=0.0)
    meta = backend.metadata()
    assert meta.settings["recover"] == "false" and "recover=false" in meta.description
    assert create_backend("scripted").metadata().settings["recover"] == "true"
    with pytest.raises(BackendError, match="recover must be true or false"):
        create_backend("scripted", recover="maybe")
