"""Shared test setup: one torch thread (the machine is shared) and headless MuJoCo."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

torch.set_num_threads(1)

# The longest tests run first, longest first, and `make test` hands them out one at a time
# (`--dist load --maxschedchunk 1`): each worker takes the next one when it is free, so the
# notebooks are shared between the workers and none is left running alone at the end. (With
# `--dist worksteal` a worker is given the first half of the list up front: it ran every
# notebook, 886 s, while the other ran all the rest in 676 s and then waited.) Measured in
# `make test` on the 2-core machine, 2026-12-19, in seconds; a test not named here runs after
# these, in collection order.
_LONGEST_FIRST = (
    "test_notebook_runs_unattended[03_synthetic_teacher]",  # 244
    "test_notebook_runs_unattended[05_ablations]",  # 208
    "test_notebook_runs_unattended[04_new_behaviour]",  # 164
    "test_notebook_runs_unattended[01_quickstart]",  # 144
    "test_notebook_runs_unattended[06_research_session]",  # 113
    "test_cartpole_learns_from_a_perfect_teacher",  # 54
    "test_an_atari_session_runs_end_to_end_and_resumes",  # 36
    "test_two_lockstep_runs_with_one_seed_are_identical",  # 33
    "test_lockstep_fits_can_stop_early_and_stay_reproducible",  # 30
    "test_browser.py",  # 28 and 21
    "test_browser_run_all.py",  # 26 and 25
    "test_untrained_policies_with_short_episodes_never_crash",  # 25
    "test_a_killed_session_resumes_with_every_acknowledged_label",  # 24
    "test_a_script_without_a_main_guard_can_run_a_session",  # 23
    "test_beside_the_agent_a_refit_waits",  # 20
    "test_evaluations_in_the_fit_process_equal_those",  # 19 and 18
    "test_a_reward_fn_teacher_teaches_what_the_env_reward",  # 19
)


def pytest_collection_modifyitems(config, items):  # type: ignore[no-untyped-def]
    def rank(item) -> int:  # type: ignore[no-untyped-def]
        return next((i for i, name in enumerate(_LONGEST_FIRST) if name in item.nodeid),
                    len(_LONGEST_FIRST))

    items.sort(key=rank)  # stable: the rest keep their order
