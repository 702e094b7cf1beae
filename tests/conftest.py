"""Shared test setup: one torch thread (the machine is shared) and headless MuJoCo."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

torch.set_num_threads(1)

# `postgres` (a throwaway server) and `new_db` (each test on SQLite and on PostgreSQL).
pytest_plugins = ["tests.postgres_for_tests"]

# The longest tests run first, longest first, and `make test` hands them out one at a time
# (`--dist load --maxschedchunk 1`): each worker takes the next one when it is free, so the
# notebooks are shared between the workers and none is left running alone at the end. (With
# `--dist worksteal` a worker is given the first half of the list up front: it ran every
# notebook, 886 s, while the other ran all the rest in 676 s and then waited.) Measured in
# `make test` on the 2-core machine, 2026-12-19 (commit 8ff462b), in seconds; a test not
# named here runs after these, in collection order.
_LONGEST_FIRST = (
    "test_notebook_runs_unattended[05_ablations]",  # 191
    "test_notebook_runs_unattended[03_synthetic_teacher]",  # 173
    "test_notebook_runs_unattended[01_quickstart]",  # 145
    "test_notebook_runs_unattended[06_research_session]",  # 143
    "test_notebook_runs_unattended[04_new_behaviour]",  # 138
    "test_notebook_runs_unattended[07_take_it_elsewhere]",  # 118 alone (2026-12-23)
    "test_browser_class.py",  # 120 at load 30, 223 at load 20-36 (2026-12-24)
    "test_notebook_runs_unattended[08_class_session]",  # 128 at load 25-75 (2026-12-24)
    "test_cartpole_learns_from_a_perfect_teacher",  # 59
    "test_notebook_runs_unattended[09_off_policy]",  # 52 beside two benchmark rows (2026-12-24)
    "test_browser_run_all.py",  # 39 and 38
    "test_a_killed_session_resumes_with_every_acknowledged_label",  # 36
    "test_browser.py",  # 31 and 22
    "test_untrained_policies_with_short_episodes_never_crash",  # 31
    "test_two_lockstep_runs_with_one_seed_are_identical",  # 30
    "test_lockstep_fits_can_stop_early_and_stay_reproducible",  # 29
    "test_an_atari_session_runs_end_to_end_and_resumes",  # 29
    "test_a_script_without_a_main_guard_can_run_a_session",  # 24
    "test_tensorboard_gets_a_run_for_the_session_and_one_for_its_baseline",  # 32 alone
    "test_a_log_changes_nothing_a_lockstep_session_computes",  # 25 alone
    "test_notebook_runs_unattended[02_bradley_terry]",  # 22
    "test_evaluations_in_the_fit_process_equal_those",  # 19 and 13
    "test_a_row_is_recorded_in_full_and_a_second_invocation_skips_it",  # 16
    "test_a_killed_fit_process_surfaces_and_a_new_start_goes_on",  # 16
    "test_beside_the_agent_a_refit_waits",  # 15
)


def pytest_collection_modifyitems(config, items):  # type: ignore[no-untyped-def]
    def rank(item) -> int:  # type: ignore[no-untyped-def]
        return next((i for i, name in enumerate(_LONGEST_FIRST) if name in item.nodeid),
                    len(_LONGEST_FIRST))

    items.sort(key=rank)  # stable: the rest keep their order
