"""Tests a user writes with the ilqg_rs pytest fixtures (copy this file into your tests/).

The fixtures come with the package (a pytest plugin): no import, no conftest.py. Run with
``pytest examples/test_with_ilqg_rs.py`` (``--ilqg-seed 3`` changes the learner's seed).
"""

import numpy as np

import ilqg_rs


def test_my_learning_run_reaches_a_tenth_of_a_millimetre(ilqg_iiwa, ilqg_learner):
    history = ilqg_rs.learn(ilqg_iiwa, ilqg_learner, tolerance=0.1, progress=False)
    assert history.converged
    # Judge by the truth: the kinematic arm ends where the last mean command puts it.
    assert ilqg_iiwa.distance(ilqg_learner.result.mean_actions[-1]) < 0.1


def test_the_physics_arm_settles_where_it_is_told(ilqg_iiwa_physics):
    command = ilqg_iiwa_physics.x0 + np.array([5.0, 10.0, 0.0, -10.0, 0.0, 5.0, 0.0])
    ilqg_iiwa_physics.reset()
    reached = ilqg_iiwa_physics.step(command)
    np.testing.assert_allclose(reached, command, atol=0.01)  # degrees


def test_my_commands_reach_the_controller_inside_the_envelope(ilqg_kst_server, ilqg_kst_arm):
    start = ilqg_kst_arm.reset()
    ilqg_kst_arm.step(start + 200.0)  # far too far: the envelope clips it before it is sent
    before, target = ilqg_kst_server.moves[-1]  # what the controller received, degrees
    assert np.all(np.abs(target - before) <= 60.0 + 1e-9)
