"""Which IPOPT options each NLP of the lap gets (fe_strategy.ocp.ipopt.start_options): the measured choices
of docs/decisions.md land on the NLPs they were measured on, and a user's ``extra`` still wins."""

from __future__ import annotations

from fe_strategy.ocp.ipopt import SolverOptions, start_options, with_start

SCALING = "ipopt.obj_scaling_factor"


def test_the_guess_stage_scales_its_objective_and_the_7dof_stage_does_not():
    # decisions.md, "Cold guess stage: objective scaling": measured on the quasi-static-wheel NLP only.
    options = SolverOptions(guess_objective_scaling=70.0)
    for start in ("cold", "refine"):
        assert start_options(options, start, "quasi_static")[SCALING] == 70.0
        assert SCALING not in start_options(options, start, "full")
    # The guess stage's other options are its start's.
    guess = start_options(options, "cold", "quasi_static")
    assert {k: v for k, v in guess.items() if k != SCALING} == start_options(options, "cold", "full")


def test_a_warm_start_keeps_its_own_objective_scaling_on_either_nlp():
    options = SolverOptions(guess_objective_scaling=70.0, warm_objective_scaling=40.0)
    for variant in ("quasi_static", "full"):
        assert start_options(options, "warm", variant)[SCALING] == 40.0


def test_the_users_extra_options_win_over_the_starts():
    options = SolverOptions(extra={SCALING: 3.0, "ipopt.mu_init": 0.5})
    merged = with_start(options, "cold", "quasi_static").extra
    assert merged[SCALING] == 3.0 and merged["ipopt.mu_init"] == 0.5
    assert with_start(SolverOptions(), "cold", "quasi_static").extra[SCALING] == SolverOptions().guess_objective_scaling
