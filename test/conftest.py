import os

from geonn_ros.ros.launcher import LEASE_ENV, DomainLease

# DDS stays on this host for every test and every child process (network rule).
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
# The caller's ROS_DOMAIN_ID if set; else a free domain leased for the whole session the way the
# ROS 2 test tools do it (domain_coordinator), handed to every child with the lease marker. Each
# pytest-xdist worker is a session of its own and leases its own domain: the controller's lease,
# inherited by every worker, would put two workers' graphs in one domain (each run then refuses
# the other's nodes as foreign).
_WORKER = os.environ.get('PYTEST_XDIST_WORKER', '')
_INHERITED_LEASE = bool(os.environ.get('ROS_DOMAIN_ID', '').strip()) and \
    os.environ.get(LEASE_ENV, '').strip() == os.environ['ROS_DOMAIN_ID'].strip()
#: a domain the caller chose (ROS_DOMAIN_ID without our lease marker): every worker would share it
_CALLERS_DOMAIN = bool(os.environ.get('ROS_DOMAIN_ID', '').strip()) and not _INHERITED_LEASE
if not os.environ.get('ROS_DOMAIN_ID', '').strip() or (_WORKER and _INHERITED_LEASE):
    _SESSION_DOMAIN = DomainLease(skip=(int(os.environ['ROS_DOMAIN_ID']),) if _INHERITED_LEASE else ())
    os.environ.update(_SESSION_DOMAIN.env)
elif _CALLERS_DOMAIN:
    os.environ.pop(LEASE_ENV, None)          # a marker for another domain is not ours

import pytest  # noqa: E402  (after the environment above, which must be set before anything imports rclpy)

# Markers (registered in pytest.ini): `make test-unit` runs -m "not graph and not slow". They are
# set here and only here (test_suite.py checks that no test module marks itself): a whole module by
# its file's stem, or one test of an otherwise unit module as ``module::function``.
#: tests that start node processes, child processes of the launcher, or an rclpy context (a DDS participant)
GRAPH_MODULES = frozenset({'test_graph', 'test_graph_faults', 'test_recorder', 'test_replay_verify_report',
                           'test_colcon', 'test_launcher', 'test_run_reliability', 'test_graph_realism',
                           'test_hosts', 'test_realtime', 'test_viz_recording', 'test_live',
                           'test_graph_fault_events', 'test_bench_scale', 'test_forkserver'})
GRAPH_TESTS = frozenset({'test_cli::test_node_subcommands_reject_bad_parameters',
                         'test_container::test_container_refuses_bad_ids_and_a_node_name_remap',
                         'test_container::test_agents_in_a_container_are_nodes_of_their_own_with_only_their_own_topics',
                         'test_container::test_container_hosting_lockstep_run_equals_sim_bit_for_bit',
                         'test_budget::test_measurement_on_this_machine_is_quick_finite_and_positive',
                         'test_budget::test_run_refuses_a_realtime_graph_this_machine_cannot_hold',
                         'test_budget::test_every_realtime_node_is_warm_before_t0',
                         'test_recording_checks::test_replay_interrupted_exits_130_with_one_line',
                         'test_stress_configs::test_stress_file_is_a_ros_params_file'})
# Every other test is unit: e.g. test_lockstep (the nodes' decisions, no rclpy), test_bag (rclpy
# serialization only, no context), test_one_source, test_layering.
#: paper-length closed-loop runs (minutes on 2 cores)
SLOW_MODULES = frozenset({'test_acceptance', 'test_kernels'})
SLOW_TESTS = frozenset({'test_adaptive::test_adaptive_holds_the_bounds_where_robust_needs_b_max',
                        'test_adaptive::test_adaptive_acceptance_at_10_ms_over_the_benchs_30_s',
                        'test_robust::test_robust_meets_the_issue_12_bounds',
                        'test_robust::test_robust_rms_at_a_quarter_ms_within_twice_the_1_ms_rms',
                        'test_robust::test_the_paper_law_misses_the_same_bounds'})

#: unit modules whose tests read results computed once per module (a batch of closed-loop runs, a set
#: of recordings): under pytest-xdist's ``--dist loadgroup`` (`make test`'s XDIST) each is one group,
#: all of it on one worker, so those results are computed once rather than once per worker (with plain
#: ``-n 2`` test_robust's 0.25 ms runs, ~40 s, were computed by both workers)
SHARED_RESULT_MODULES = frozenset({'test_robust', 'test_acceptance', 'test_recording_checks'})

#: run first: the longest test (75-115 s, a compile of every kernel into an empty cache); on two workers
#: the other worker's share then runs beside it rather than after it (pytest-xdist hands tests out in order)
FIRST_TESTS = frozenset({'test_kernels::test_compile_fills_an_empty_cache_and_check_sees_it'})


#: a graph test that fails gets this many more tries (pytest-rerunfailures), as ROS 2's own CI
#: reruns its launch tests (`colcon test --retest-until-pass`): their pass/fail can hang on DDS
#: discovery and scheduling on a loaded machine. A test that fails every try fails; each rerun is
#: listed with its first failure at the end of the run (pytest_terminal_summary below).
GRAPH_RERUNS = 1


def marked(module: str, function: str, modules: frozenset, tests: frozenset) -> bool:
    return module in modules or f'{module}::{function}' in tests


def pytest_configure(config):
    """Graph tests on several workers need a domain each: a caller's ROS_DOMAIN_ID would be shared."""
    workers = getattr(config.option, 'numprocesses', None)          # pytest-xdist's -n (None without it)
    worker = hasattr(config, 'workerinput')                       # this process is an xdist worker
    if not worker and workers and _CALLERS_DOMAIN and 'not graph' not in (config.option.markexpr or ''):
        raise pytest.UsageError(f'graph tests on several workers (-n) need a domain each, and ROS_DOMAIN_ID='
                                f'{os.environ["ROS_DOMAIN_ID"]} would be shared by all of them: unset it '
                                '(each worker then leases a free one), or run the graph tests without -n')


def _name(item) -> tuple[str, str]:
    """(module, function) of a collected test, as the marker sets name it."""
    return item.path.stem, getattr(item, 'originalname', item.name)


def pytest_collection_modifyitems(config, items):
    rerun = config.pluginmanager.hasplugin('rerunfailures')     # the test extra installs it
    for item in items:
        module, function = _name(item)
        graph = marked(module, function, GRAPH_MODULES, GRAPH_TESTS)
        if graph:
            item.add_marker(pytest.mark.graph)
            if rerun:
                item.add_marker(pytest.mark.flaky(reruns=GRAPH_RERUNS))
        else:
            item.add_marker(pytest.mark.unit)
        if marked(module, function, SLOW_MODULES, SLOW_TESTS):
            item.add_marker(pytest.mark.slow)
        if module in SHARED_RESULT_MODULES:
            item.add_marker(pytest.mark.xdist_group(module))
    items.sort(key=lambda it: not marked(*_name(it), frozenset(), FIRST_TESTS))      # stable: the rest in order


@pytest.fixture
def probe():
    """A graph probe node (graph_support.Probe) of this process, closed after the test."""
    from graph_support import Probe
    with Probe() as p:
        yield p


def pytest_runtest_logreport(report):
    """Keep the first failure of a graph test that is rerun: the log says what failed, not only that."""
    if report.outcome == 'rerun':
        _RERUNS.append((report.nodeid, report.longreprtext))


_RERUNS: list = []


def pytest_terminal_summary(terminalreporter):
    if _RERUNS:
        terminalreporter.section(f'{len(_RERUNS)} graph test(s) failed once and were rerun (conftest.GRAPH_RERUNS)')
        for nodeid, text in _RERUNS:
            terminalreporter.write_line(f'RERUN {nodeid}: first failure:')
            terminalreporter.write_line('\n'.join(text.splitlines()[-25:]))


def pytest_sessionfinish(session, exitstatus):
    """The shared memory of the nodes this session killed (SIGKILL tests, a crash): Fast DDS removes a
    participant's segment in its exit handlers only (launcher.remove_dead_fastdds_segments)."""
    from geonn_ros.ros.launcher import remove_dead_fastdds_segments
    remove_dead_fastdds_segments()
