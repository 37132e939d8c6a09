"""The test suite's one piece of configuration: which tests the quick loop leaves out.

``make test`` (and CI) runs every test.  ``make test-fast`` runs those not
marked ``slow``, for the edit-and-test loop: under a minute on a 2-core
machine.  A test is slow if it starts processes (MPI ranks, Zenoh agents, a
``khop run`` to be interrupted), runs networks of thousands of agents, or
simply took over a second in ``pytest --durations=0``; the lists below
name them, the modules whole and the tests by function (every parameter).
A new test that takes seconds belongs here too.
"""

from __future__ import annotations

import pytest

#: Modules whose every test is slow.
SLOW_MODULES = frozenset(
    {
        "test_deploy.py",
        "test_deploy_processes.py",
        "test_engines_team.py",
        "test_examples.py",
        "test_fuzz.py",
        "test_implicit_scale.py",
        "test_interrupts.py",
        "test_kernels.py",
        "test_mpi.py",
        "test_mpi_build.py",
        "test_notebook.py",
        "test_plan_files.py",
        "test_robustness.py",
        "test_study.py",
        "test_study_interrupts.py",
        "test_wire_auth.py",
    }
)

#: Tests elsewhere that are slow, as ``module::function``.
SLOW_TESTS = frozenset(
    {
        "test_agent.py::test_one_agents_law_equals_its_row_of_the_vectorised_law_bit_for_bit",
        "test_agent.py::test_per_agent_rates_equal_vectorised_bit_for_bit",
        "test_api_edges.py::test_times_in_json_are_rounded_to_the_step",
        "test_api_edges.py::test_tuple_labels_from_networkx_run_and_are_stored_as_text",
        "test_closed_loop.py::test_euler_floor_band_on_other_graphs",
        "test_closed_loop.py::test_run_that_diverges_is_refused_with_the_time",
        "test_compare.py::test_cli_compare_json",
        "test_compare.py::test_cli_compare_table_and_default_folder",
        "test_compare.py::test_must_show_spectra_of_agent_2",
        "test_compare.py::test_same_gains_runs_the_predecessor_with_the_khop_design",
        "test_contracts.py::test_compare_json_validates",
        "test_contracts.py::test_summary_json_of_every_engine_validates",
        "test_controllers.py::test_padded_and_rank_by_rank_sums_are_the_same_floats",
        "test_disturbance.py::test_a_constant_disturbance_moves_the_paper_consensus_as_linear_analysis_predicts",
        "test_figures_graph.py::test_khop_plot_and_the_report_carry_the_plane_and_the_graph",
        "test_implicit.py::test_paper_implicit_reaches_exact_zero_within_the_bounds",
        "test_implicit.py::test_stacking_changes_the_work_not_the_answer",
        "test_netcdf_cf.py::test_khop_deploy_writes_a_described_file",
        "test_netcdf_cf.py::test_khop_run_on_2_ranks_writes_a_described_file",
        "test_objective.py::test_on_true_states_a_consensus_path_decays_at_lambda2",
        "test_objective.py::test_sparse_and_dense_lambda2_agree_on_3000_nodes",
        "test_objective.py::test_the_sparse_lambda_max_converges_when_asked",
        "test_output.py::test_a_second_run_replaces_the_first_whole",
        "test_output.py::test_an_interrupted_run_leaves_the_previous_folder_as_it_was",
        "test_output.py::test_an_unstable_nominal_loop_is_named_in_design_run_and_summary",
        "test_output_scale_plotting.py::test_shared_reads_draw_what_each_figure_draws_alone",
        "test_pairs.py::test_random_graphs_build_the_same_structure",
        "test_plotting.py::test_above_the_legend_limit_the_figures_draw_the_distribution",
        "test_plotting.py::test_every_figure_renders_at_the_one_dpi",
        "test_plotting.py::test_figures_use_a_fixed_layout_that_keeps_every_label_inside",
        "test_premise_engines.py::test_a_sync_deploy_measures_the_premises_of_the_agents_engine",
        "test_premise_engines.py::test_khop_run_on_2_mpi_ranks_writes_the_local_premises",
        "test_reference_phat.py::test_observer_rates_match",
        "test_report.py::test_cli_run_animate_writes_a_gif",
        "test_report.py::test_cli_run_writes_report",
        "test_report.py::test_compare_report_is_self_contained",
        "test_report.py::test_report_figures_come_from_the_plotting_layer_at_its_dpi",
        "test_report.py::test_run_report_is_self_contained",
        "test_reports.py::test_large_rows_equal_the_per_agent_lookups",
        "test_reports.py::test_the_cli_prints_distributions_for_a_large_network",
        "test_results.py::test_cli_run_writes_results",
        "test_results.py::test_readme_python_example_runs",
        "test_setup_speed_pairs.py::test_the_compiled_paths_agree_on_larger_graphs",
        "test_streaming.py::test_a_partial_recording_is_plotted_and_reported_from_its_file",
        "test_streaming.py::test_a_results_file_stays_under_max_bytes",
        "test_streaming.py::test_an_interrupted_run_leaves_a_valid_file_of_the_steps_so_far",
        "test_streaming.py::test_output_agents_record_full_arrays_for_those_only",
        "test_summary_memory.py::test_the_columnar_csv_holds_no_row_of_its_own",
        "test_summary_memory.py::test_the_initial_norms_by_blocks_are_the_whole_ones",
        "test_team.py::test_mixed_team_reaches_exact_zero_and_its_formation",
        "test_team.py::test_state_space_team_equals_the_toml_team",
        "test_verdicts.py::test_compare_verdicts_have_reasons",
        "test_verdicts.py::test_demo_says_no_fails_for_a_bound_T_cannot_reach",
        "test_verified.py::test_a_watts_strogatz_formation_is_met_under_implicit_and_refused_with_a_reason_under_euler",
        "test_verified.py::test_the_implicit_paper_ends_with_every_premise_met",
    }
)


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.path.name
        if module in SLOW_MODULES or f"{module}::{item.originalname}" in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)
