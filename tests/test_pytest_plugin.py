"""The pytest plugin (``pytest11`` entry point ``ilqg_rs``): its fixtures in a fresh pytest run,
as a user's test suite gets them, and the example test file a user would copy."""

from __future__ import annotations

from importlib import metadata
from pathlib import Path

pytest_plugins = ("pytester",)

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "test_with_ilqg_rs.py"


def test_the_plugin_is_registered_by_the_package():
    plugins = {entry.name: entry.value for entry in metadata.entry_points(group="pytest11")}
    assert plugins.get("ilqg_rs") == "ilqg_rs.pytest_plugin"


def test_the_example_a_user_copies_passes(pytester):
    pytester.makepyfile(test_user=EXAMPLE.read_text(encoding="utf-8"))
    result = pytester.runpytest_subprocess("-W", "error", "-p", "no:cacheprovider")
    result.assert_outcomes(passed=3)


def test_the_fixtures_are_what_they_say(pytester):
    pytester.makepyfile(
        test_fixtures="""
        import numpy as np

        import ilqg_rs
        from ilqg_rs.arm import FakeKstServer, KstArm
        from ilqg_rs.envs import IiwaPositioning


        def test_environments(ilqg_iiwa, ilqg_iiwa_physics):
            assert isinstance(ilqg_iiwa, IiwaPositioning) and ilqg_iiwa.mode == "kinematic"
            assert ilqg_iiwa.distance(ilqg_iiwa.x0) == IiwaPositioning.situation("S").distance(np.zeros(7))
            assert ilqg_iiwa_physics.mode == "physics" and ilqg_iiwa_physics.n_threads == 1
            assert ilqg_iiwa_physics.x0[0] == 140.0


        def test_learner(ilqg_learner, ilqg_iiwa, ilqg_seed):
            assert ilqg_learner.seed == ilqg_seed == 7
            assert ilqg_learner.cost_model == "task"
            np.testing.assert_array_equal(ilqg_learner.targets, ilqg_iiwa.target_points)


        def test_server_and_arm(ilqg_kst_server, ilqg_kst_arm):
            assert isinstance(ilqg_kst_server, FakeKstServer) and ilqg_kst_server.host == "127.0.0.1"
            assert isinstance(ilqg_kst_arm, KstArm) and ilqg_kst_arm.envelope is not None
            np.testing.assert_allclose(ilqg_kst_arm.reset(), ilqg_kst_server.env.x0, atol=1e-3)
            assert ilqg_kst_server.connections == 1
        """
    )
    result = pytester.runpytest_subprocess("-W", "error", "-p", "no:cacheprovider", "--ilqg-seed", "7")
    result.assert_outcomes(passed=3)
    # Off when asked: the fixtures are gone.
    off = pytester.runpytest_subprocess("-p", "no:ilqg_rs", "-p", "no:cacheprovider", "-k", "learner")
    off.stdout.fnmatch_lines(["*fixture 'ilqg_learner' not found*"])


def test_the_fake_servers_time_scale_is_an_option(pytester):
    pytester.makepyfile(
        test_scale="""
        def test_scale(ilqg_kst_server):
            assert ilqg_kst_server.time_scale == 0.01
        """
    )
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider", "--ilqg-time-scale", "0.01")
    result.assert_outcomes(passed=1)
