"""The installed pytest plugin (``palpate.pytest_plugin``) and its in-process node set
(``palpate.testing``): the entry point, the fixtures and the marker, bad input failing at
set-up with the CLI's words, teardown that leaves nothing behind, and a lab's test file
outside ``tests/`` (the worked example) passing on the entry point alone."""

from __future__ import annotations

import fcntl
import os
import re
import signal
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from importlib.metadata import entry_points
from pathlib import Path

import numpy as np
import psutil
import pytest

# Imported before pytester snapshots sys.modules: rclpy's extension cannot load twice.
from palpate import cli, testing
from palpate.testing import InProcessNodeSet, NodeSetError, NodeSetOptions
from msgs_py import codecs, names, qos
from sensor_msgs.msg import PointCloud2

from conftest import KEEP_FINISHED_RUNS, REPO, RUNS, run_basetemp  # noqa: E402

pytestmark = pytest.mark.ros
pytest_plugins = ["pytester"]

EXAMPLE = REPO / "examples" / "test_my_controller.py"


def os_threads() -> int:
    """Threads of this process as the kernel sees them (rclpy's and Fast DDS's native ones too)."""
    return len(os.listdir("/proc/self/task"))


def threads_back_to(tasks: int, threads: set, timeout_s: float = 5.0) -> bool:
    """True once this process has ``tasks`` kernel threads and exactly the Python ``threads``
    again; a native thread of a destroyed participant can take a moment to join on a busy
    machine, a leaked one never does."""
    deadline = time.monotonic() + timeout_s
    while True:
        if os_threads() == tasks and set(threading.enumerate()) == threads:
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)


def lock_is_free(domain: int) -> bool:
    """True when no open file (of any process) holds the lock of ``domain``."""
    with open(testing.LOCK_DIR / f"{domain}.lock", "a+") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return False
        fcntl.flock(handle, fcntl.LOCK_UN)
    return True


def cli_error(capsys, *argv: str) -> str:
    """What ``palpate build`` prints after ``error:`` for the same input."""
    assert cli.main(["build", *argv]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("palpate build: error: "), err
    return err[len("palpate build: error: "):]


@pytest.fixture
def warm(palpate_model_cache):
    """One node set started and closed first: Fast DDS and numba start their process-wide
    threads once, on first use, and keep them; what a node set leaves is counted after that."""
    with InProcessNodeSet(model_cache=palpate_model_cache):
        pass
    return palpate_model_cache


# --------------------------------------------------------------------------- registration


def test_the_plugin_is_registered_by_the_entry_point_and_loaded_here(request):
    plugins = {ep.name: ep.value for ep in entry_points(group="pytest11")}
    assert plugins.get("palpate") == "palpate.pytest_plugin"
    assert request.config.pluginmanager.has_plugin("palpate")


def test_loading_the_plugin_imports_no_rclpy():
    # Every pytest run in the environment loads the plugin; rclpy waits for the fixtures.
    code = ("import sys, palpate.pytest_plugin\n"
            "print(sorted(m for m in ('rclpy', 'palpate.testing') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"


def test_p_palpate_loads_it_without_the_autoload(tmp_path):
    env = dict(os.environ, PYTEST_DISABLE_PLUGIN_AUTOLOAD="1")
    command = [sys.executable, "-m", "pytest", "--markers", "-p", "no:cacheprovider"]
    bare = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    named = subprocess.run(command + ["-p", "palpate"], cwd=tmp_path, env=env, capture_output=True, text=True,
                           timeout=60)
    assert "@pytest.mark.palpate(" not in bare.stdout
    assert named.returncode == 0 and "@pytest.mark.palpate(input=None" in named.stdout, named.stderr


# --------------------------------------------------------------------------- domain ids


def test_palpate_domain_holds_a_locked_id_on_this_machine_only(palpate_domain):
    assert palpate_domain in testing.DOMAIN_IDS
    assert os.environ["ROS_DOMAIN_ID"] == str(palpate_domain)
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert palpate_domain in testing.held_domain_ids()
    assert not lock_is_free(palpate_domain)
    other = testing.acquire_domain_id()
    try:
        assert other != palpate_domain
    finally:
        testing.release_domain_id(other)
    assert lock_is_free(other)


def test_a_domain_held_by_a_process_that_dies_is_free_again():
    code = ("import sys, time; from palpate.testing import acquire_domain_id\n"
            "print(acquire_domain_id(), flush=True); time.sleep(60)")
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        domain = int(holder.stdout.readline())
        assert not lock_is_free(domain)
        assert domain not in testing.held_domain_ids()
    finally:
        holder.send_signal(signal.SIGKILL)  # no release, no atexit: only the kernel lets go
        holder.wait(timeout=10)
        holder.stdout.close()
    assert lock_is_free(domain)


# --------------------------------------------------------------------------- options


@pytest.mark.parametrize("options, message", [
    ({"labels": "205"}, "labels must be an integer or a list of integers"),
    ({"labels": [205, 2.5]}, "labels must be an integer or a list of integers"),
    ({"particles": 0}, "particles must be an integer >= 1"),
    ({"particles": True}, "particles must be an integer >= 1"),
    ({"rate_hz": -5.0}, "rate_hz must be a number > 0"),
    ({"phantom_scale": float("nan")}, "phantom_scale must be a number > 0"),
    ({"timeout": 0}, "timeout must be a number of seconds > 0"),
    ({"input": ""}, "input must be a path or 'phantom'"),
    ({"sim": {"rate_hz": 30.0}}, "sim sets rate_hz: give it as the option of its own"),
    ({"builder": {"particles": 300}}, "builder sets particles"),
    ({"sim": [("solver.iterations", 8)]}, "sim must be a mapping of parameter names to values"),
])
def test_bad_options_are_refused_before_anything_starts(options, message):
    before = testing.held_domain_ids()
    with pytest.raises(NodeSetError, match=message.replace("(", r"\(").replace(")", r"\)")):
        NodeSetOptions(**options)
    assert testing.held_domain_ids() == before


def test_options_name_unknown_keys_and_normalise_the_rest(tmp_path):
    with pytest.raises(NodeSetError, match=r"unknown palpate marker key 'bogus'; known: input, labels"):
        NodeSetOptions.from_mapping({"particles": 300, "bogus": 1}, what="palpate marker")
    options = NodeSetOptions(input=tmp_path / "x.nii.gz", labels=205, particles=np.int64(300), rate_hz=30)
    assert options.input == str(tmp_path / "x.nii.gz") and options.labels == (205,)
    assert options.builder_parameters() == {"input_path": str(tmp_path / "x.nii.gz"), "labels": [205],
                                            "particles": 300}
    assert options.sim_parameters() == {"rate_hz": 30.0}
    assert NodeSetOptions(input="phantom").input is None
    assert options.cache_name() != NodeSetOptions(input=tmp_path / "x.nii.gz", labels=[205, 420]).cache_name()


# --------------------------------------------------------------------------- the node set, through the fixture


def _lower_wall_point(model) -> tuple[np.ndarray, np.ndarray]:
    """The vertex furthest along -x in the lower half of the phantom (the LV free wall), and -x."""
    vertices = model.vertices
    lower = vertices[vertices[:, 2] < np.median(vertices[:, 2])]
    return lower[np.argmin(lower[:, 0])].astype(np.float64), np.array([-1.0, 0.0, 0.0])


def test_node_set_touch_pin_and_the_users_own_node(palpate_node_set):
    heart = palpate_node_set
    model = heart.model
    assert heart.builder.get_parameter("edge_factor").value == 1.9  # config/builder.yaml
    assert model.n_particles == 2100  # config/builder.yaml's default, the phantom
    frames = []
    heart.node.create_subscription(PointCloud2, names.PARTICLE_POSES,
                                   lambda msg: frames.append(codecs.poses_from_msg(msg)), qos.POSES_SUBSCRIBER)
    heart.wait_until(lambda: len(frames) >= 3, timeout=10.0, what="the user's node's frames")
    assert frames[-1].model_version == model.version

    rest = heart.wait_poses(1)[0]
    assert rest.shape == (model.n_particles, 7)
    np.testing.assert_allclose(rest[:, :3], model.particles, atol=2e-3)
    np.testing.assert_allclose(np.linalg.norm(rest[:, 3:], axis=1), 1.0, atol=1e-5)
    point, outward = _lower_wall_point(model)
    near = np.argsort(np.linalg.norm(model.particles - point, axis=1))[:4]
    heart.touch_begin("finger", point)
    heart.touch_move("finger", point + 0.004 * outward)
    pulled = heart.wait_poses(60)[-1]
    assert ((pulled[near, :3] - rest[near, :3]) @ outward).mean() > 0.002  # pulled out towards the target
    heart.pin("finger")
    heart.touch_end("finger")
    held = heart.wait_poses(30)[-1]
    assert ((held[near, :3] - rest[near, :3]) @ outward).mean() > 0.002  # the pin holds it after the lift
    with pytest.raises(ValueError, match="touch id"):
        heart.touch_begin("", point)
    with pytest.raises(ValueError, match="point"):
        heart.touch_begin("other", [0.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="n must be an integer >= 1"):
        heart.wait_poses(0)


@pytest.mark.palpate(particles=300, sim={"solver.tether": True, "solver.tether_compliance": 1e-4})
def test_force_reads_the_sims_force_topic_of_the_touch(palpate_node_set):
    # Held in place by the tether, the heart pulls back on a finger that pulls it out,
    # along the pull and harder the further it is pulled.
    heart = palpate_node_set
    point, outward = _lower_wall_point(heart.model)
    heart.touch_begin("finger", point)
    magnitudes = []
    for depth in (0.0015, 0.003):
        heart.touch_move("finger", point + depth * outward)
        heart.wait_poses(45)
        force = heart.force("finger")
        assert force.shape == (3,) and np.all(np.isfinite(force))
        assert abs(force @ outward) > 0.8 * np.linalg.norm(force)
        magnitudes.append(np.linalg.norm(force))
    assert 0.0 < magnitudes[0] < magnitudes[1]
    with pytest.raises(TimeoutError, match="force of touch 'nobody'"):
        heart.force("nobody", timeout=0.3)


@pytest.mark.palpate(particles=300, sim={"touch_timeout_s": 0.6})
def test_a_touch_held_longer_than_the_sims_timeout_stays(palpate_node_set):
    # The sim ends a touch it has not heard of for touch_timeout_s; the node set keeps its own alive.
    heart = palpate_node_set
    point, outward = _lower_wall_point(heart.model)
    heart.touch_begin("held", point)
    heart.touch_move("held", point + 0.003 * outward)
    heart.wait_until(lambda: heart.sim.stats()["touches"] == 1, what="the touch")
    heart.wait_poses(int(2.0 * heart.sim.get_parameter("rate_hz").value), timeout=20.0)  # > 3 timeouts
    stats = heart.sim.stats()
    assert stats["touches"] == 1 and stats["touches_timed_out"] == 0
    heart.touch_end("held")
    heart.wait_until(lambda: heart.sim.stats()["touches"] == 0, what="the lift")
    assert heart.sim.stats()["touches_timed_out"] == 0


@pytest.mark.palpate(particles=300, rate_hz=20.0)
class TestMarkers:
    @pytest.mark.palpate(rate_hz=30.0, sim={"solver.iterations": 8})
    def test_the_closest_marker_wins_per_key(self, palpate_node_set):
        heart = palpate_node_set
        assert heart.model.n_particles == 300
        assert heart.sim.get_parameter("rate_hz").value == 30.0
        assert heart.sim.get_parameter("solver.iterations").value == 8
        assert heart.builder.get_parameter("particles").value == 300

    @pytest.mark.palpate(builder={"cut_radius_mm": 2.5})
    def test_a_cut_publishes_the_cut_model_and_the_sim_streams_it(self, palpate_node_set):
        heart = palpate_node_set
        base = heart.model
        point, outward = _lower_wall_point(base)
        along = np.array([0.0, 0.0, 1.0])
        points = point + 0.5e-3 * outward + np.outer([-4e-3, 0.0, 4e-3], along)
        cut = heart.cut(points, np.tile(-outward, (3, 1)))
        assert cut.version != base.version and heart.model.version == cut.version
        assert cut.voxels.shape[0] < base.voxels.shape[0]
        assert heart.wait_poses(2)[-1].shape == (cut.n_particles, 7)
        with pytest.raises(ValueError, match="the builder did not cut"):
            heart.cut(points[:1], [[1.0, 0.0, 0.0]])  # one point is no stroke
        assert heart.model.version == cut.version


# --------------------------------------------------------------------------- bad input and teardown


BAD_AND_RAISING = '''
import pytest

@pytest.mark.palpate(particles=300, bogus=1)
def test_unknown_key(palpate_node_set):
    pass

@pytest.mark.palpate(input={missing!r})
def test_missing_input(palpate_node_set):
    pass

@pytest.mark.palpate(input={labels!r}, labels=[7])
def test_absent_label(palpate_node_set):
    pass

@pytest.mark.palpate(particles=300, sim={{"solver.bogus": 1.0}})
def test_unknown_sim_parameter(palpate_node_set):
    pass

@pytest.mark.palpate(particles=300)
def test_raises_inside(palpate_node_set):
    palpate_node_set.wait_poses(1)
    raise RuntimeError("the user's test fails here")
'''


def test_bad_input_fails_at_set_up_like_the_cli_and_nothing_is_left(pytester, capsys, warm, tmp_path,
                                                                      monkeypatch, own_state_home):
    missing = tmp_path / "missing.nii.gz"
    labels = tmp_path / "labels.npz"
    label_map = np.zeros((12, 12, 12), dtype=np.int32)
    label_map[2:6, 2:10, 2:10], label_map[6:10, 2:10, 2:10] = 1, 2
    np.savez(labels, mask=label_map, spacing=np.array([1.0, 1.0, 1.0]))
    cli_missing = cli_error(capsys, str(missing), "-o", str(tmp_path / "out.npz"))
    cli_absent = cli_error(capsys, str(labels), "--labels", "7", "-o", str(tmp_path / "out.npz"))
    assert "file not found" in cli_missing and "not present" in cli_absent

    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))  # where the node sets' state folders go
    tasks, threads, domains = os_threads(), set(threading.enumerate()), testing.held_domain_ids()
    pytester.makepyfile(test_lab=BAD_AND_RAISING.format(missing=str(missing), labels=str(labels)))
    # pytest-rerunfailures (colcon's dependency) starts a server thread in a session that runs
    # inside an xdist worker (make test's): not the plugin's thread, so not counted here.
    result = pytester.runpytest_inprocess("-p", "no:cacheprovider", "-p", "no:rerunfailures",
                                          f"--palpate-model-cache={warm}")

    result.assert_outcomes(errors=4, failed=1)
    text = result.stdout.str()
    assert "palpate_node_set: unknown palpate marker key 'bogus'; known: input, labels" in text
    assert f"palpate_node_set: the builder could not build the model: build failed: ValueError: {cli_missing}" in text
    assert f"palpate_node_set: the builder could not build the model: build failed: ValueError: {cli_absent}" in text
    assert "palpate_node_set: the sim (palpate_sim) has no parameter 'solver.bogus'" in text
    assert "RuntimeError: the user's test fails here" in text
    assert threads_back_to(tasks, threads), (os_threads(), tasks, threading.enumerate())
    assert psutil.Process().children() == []
    assert testing.held_domain_ids() == domains
    assert not list(scratch.glob("palpate-node-set-*"))
    assert not any(own_state_home.rglob("*"))


def test_close_leaves_no_thread_process_lock_or_state_file(warm, own_state_home):
    tasks, threads = os_threads(), set(threading.enumerate())
    node_set = InProcessNodeSet(model_cache=warm).start()
    domain, state = node_set.domain_id, node_set.state_dir
    try:
        assert os_threads() > tasks and not lock_is_free(domain)
        point, outward = _lower_wall_point(node_set.model)
        node_set.touch_begin("p", point)
        node_set.pin("p")
        node_set.wait_until(lambda: any(state.glob("*-pins-*.json")), timeout=10.0, what="the sim's pins file")
    finally:
        node_set.close()
    assert threads_back_to(tasks, threads), (os_threads(), tasks, threading.enumerate())
    assert psutil.Process().children() == []
    assert lock_is_free(domain) and domain not in testing.held_domain_ids()
    assert not state.exists()
    assert not any(own_state_home.rglob("*"))
    node_set.close()  # a second close does nothing
    with pytest.raises(RuntimeError, match="not running"):
        node_set.wait_poses(1)


def test_an_exception_in_the_with_block_still_tears_down(warm):
    tasks, threads = os_threads(), set(threading.enumerate())
    with pytest.raises(KeyError):
        with InProcessNodeSet(model_cache=warm) as node_set:
            domain, state = node_set.domain_id, node_set.state_dir
            raise KeyError("inside")
    assert threads_back_to(tasks, threads), (os_threads(), tasks, threading.enumerate())
    assert lock_is_free(domain) and not state.exists()


def test_a_failing_user_callback_fails_the_next_wait(warm):
    with pytest.raises(NodeSetError, match="raised: ZeroDivisionError"):
        with InProcessNodeSet(model_cache=warm) as node_set:
            node_set.node.create_subscription(PointCloud2, names.PARTICLE_POSES, lambda msg: 1 / 0,
                                              qos.POSES_SUBSCRIBER)
            node_set.wait_poses(30)


# --------------------------------------------------------------------------- a lab's own test files


def _pytest(args: list[str], cwd: Path, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pytest", *args], cwd=cwd, env={**os.environ, **env},
                          capture_output=True, text=True, timeout=280)


def readme_example() -> str:
    """The test in the README's section "Testing your own nodes against palpate"."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = text.split("## Testing your own nodes against palpate", 1)[1].split("\n## ", 1)[0]
    return section.split("```python\n", 1)[1].split("```", 1)[0]


def test_the_readme_and_the_worked_example_pass_outside_the_repository(tmp_path, warm):
    # A lab's folder: its own strict settings, the two examples copied in, palpate only installed.
    lab = tmp_path / "lab"
    lab.mkdir()
    (lab / "pytest.ini").write_text("[pytest]\naddopts = --strict-markers\nfilterwarnings =\n    error\n")
    (lab / EXAMPLE.name).write_text(EXAMPLE.read_text(encoding="utf-8"), encoding="utf-8")
    (lab / "test_readme.py").write_text(readme_example(), encoding="utf-8")
    result = _pytest(["-q", "-p", "no:cacheprovider", f"--palpate-model-cache={warm}"], lab)
    assert result.returncode == 0, (result.stdout + result.stderr)[-4000:]
    assert "3 passed" in result.stdout


def test_pytest_examples_runs_with_the_repositorys_settings(warm):
    result = _pytest(["examples/", "-q", "-p", "no:cacheprovider", f"--palpate-model-cache={warm}"], REPO)
    assert result.returncode == 0, (result.stdout + result.stderr)[-4000:]
    # every example test function ran and passed (none skipped or deselected)
    expected = sum(len(re.findall(r"^def test_", path.read_text(encoding="utf-8"), flags=re.M))
                   for path in sorted((REPO / "examples").glob("test_*.py")))
    assert expected >= 2 and f"{expected} passed" in result.stdout, result.stdout[-2000:]


# --------------------------------------------------------------------------- this suite's own isolation


def test_each_run_of_this_suite_has_its_own_temporary_folder(tmp_path, request):
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker:  # make test's workers: one folder per worker inside the run's (the controller's)
        run = RUNS / f"run-{os.getppid()}"
        assert request.config.getoption("basetemp") == str(run / f"popen-{worker}")
        assert tmp_path.is_relative_to(run)
        return
    if request.config.getoption("basetemp") != str(run_basetemp()):
        pytest.skip("--basetemp was given")
    assert tmp_path.is_relative_to(run_basetemp())
    assert run_basetemp().name == f"run-{os.getpid()}"


def test_finished_runs_folders_are_pruned_and_live_ones_kept(tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    dead = []
    for index in range(KEEP_FINISHED_RUNS + 2):
        child = subprocess.Popen([sys.executable, "-c", "pass"])
        child.wait()
        path = runs / f"run-{child.pid}"
        path.mkdir()
        os.utime(path, (1_000_000 + index, 1_000_000 + index))
        dead.append(path)
    live = runs / f"run-{os.getppid()}"
    live.mkdir()
    mine = run_basetemp(runs, pid=12345678)
    assert mine == runs / "run-12345678"
    assert live.is_dir()
    assert [p.is_dir() for p in dead] == [False, False] + [True] * KEEP_FINISHED_RUNS
