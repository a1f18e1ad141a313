"""What a user waits for (issue 16): each command run as its own process, several times.

    .venv/bin/python bench/wait.py [--repeat 3] [--cold-repeat 1] [--quick] [--output FILE]

Prints min / median / max wall and CPU time per command, with the machine's load
average over each case, and writes bench/results/wait.json.  CPU time is the process
and every descendant: ``os.wait4`` for a command that ends by itself, psutil's
``cpu_times`` of the live process tree where the run is stopped at a moment (the first
pose).  DDS stays on this machine (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``), in a
domain of this run's own.

Cases (each "before" is measured in the same run):

- ``palpate warm`` into an empty kernel cache: what ``make setup`` adds.
- the first ``palpate build phantom`` after set-up: with an empty kernel cache
  (``NUMBA_CACHE_DIR`` a new empty folder: every kernel compiles, as before ``palpate
  warm``) and with the cache ``palpate warm`` filled; stage time (the builder's stages,
  without load and write) and the kernels compiled (new files in the cache folder).
- ``palpate build ct_train_1002_label.nii.gz --labels 205`` (warm), end to end, and
  the same volume's ``load_volume`` in a fresh process with ISA-L and with zlib.
- ``palpate up`` to the first ``/particle_poses`` frame, phantom and MM-WHS 1002 label
  205, the model built (``--no-model-cache``: every start before this change) and
  republished from the model cache; the nodes' log lines give the time line.
- the sim at 60 Hz with 2 100 particles: its process's CPU share against its own step
  time (``step_ms_mean`` of its ``/diagnostics``) and a step loop in this process.
- a node that cannot start (``palpate-sim -p rate_hz:=-5.0``, ``palpate-bridge -p
  host:=0.0.0.0`` without a token, ``palpate-builder -p particles:=-3``): time to its
  error, exit status, and whether it is one ``[ERROR]`` line without a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import psutil

REPO = Path(__file__).resolve().parents[1]
for package in ("dual_model_builder", "dual_model_sim", "touch_bridge", "msgs_py", "palpate"):
    sys.path.insert(0, str(REPO / package))
# The probe below is an older participant than the nodes it waits for: with Fast DDS's
# default 3 s announcements it would find the sim up to 3 s after the sim's first frame
# (bench/discovery.py). It gets the profile `palpate up` gives its nodes, as a user's own
# long-running node should (docs/ros.md, "Discovery on one machine").
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")  # the probe's own node too
from palpate.launch import use_discovery_profile  # noqa: E402

use_discovery_profile(os.environ, REPO / "config")
DATA = Path(os.environ.get("PALPATE_DATA", REPO.parent / "shared" / "data"))
CT = DATA / "mmwhs" / "ct_train_1002_label.nii.gz"
BIN = Path(sys.executable).parent
STAGES = ("prepare", "graph", "marching_cubes", "mesh_reduction", "weights")
_STAGE_LINE = re.compile(r"^\s*(?:\[[# ]*\]\s+\d+% )?(\w+)\s.*\((\d+\.\d+) s\)\s*$")
_LOG_STAMP = re.compile(r"^\[(?:INFO|WARN|ERROR|DEBUG)\] \[(\d+\.\d+)\] \[(\w+)\]: (.*)$")
#: (key, node, pattern) of the node log lines that mark the start-up's time line.
TIMELINE = (("builder_started", "palpate_builder", r"^(building|republishing)"),
            ("model_published", "palpate_builder", r"^published model version"),
            ("sim_ready", "palpate_sim", r"ready"),
            ("sim_has_model", "palpate_sim", r"^model version .* replaces"),
            ("bridge_ready", "palpate_bridge", r"^bridge up"))


# --------------------------------------------------------------------------- plumbing

def env_for(domain: int, *, numba_cache: Path, model_cache: Path, state: Path) -> dict[str, str]:
    return {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": str(domain),
            "PYTHONUNBUFFERED": "1", "NUMBA_CACHE_DIR": str(numba_cache),
            "PALPATE_MODEL_CACHE": str(model_cache), "XDG_STATE_HOME": str(state)}


def cache_files(folder: Path) -> dict[str, tuple[int, int]]:
    """(size, mtime) of every file of a numba cache folder: a compile adds or rewrites one."""
    return {str(p): (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*") if p.is_file()}


def compiled_since(folder: Path, before: dict[str, tuple[int, int]]) -> int:
    """Kernel versions written to the cache since ``before`` (one .nbi index per kernel)."""
    now = cache_files(folder)
    return sum(1 for path, stamp in now.items() if path.endswith(".nbi") and before.get(path) != stamp)


class Loads:
    """The 1-minute load average, sampled once a second while a case runs."""

    def __init__(self) -> None:
        self.samples: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.samples.append(os.getloadavg()[0])
            self._stop.wait(1.0)

    def __enter__(self) -> "Loads":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.samples.append(os.getloadavg()[0])


def run(cmd: list[str], env: dict[str, str], *, timeout_s: float = 900.0) -> dict[str, Any]:
    """Run ``cmd`` to its end: wall seconds, CPU seconds of it and its descendants (wait4),
    exit status, output."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        start = time.perf_counter()
        process = subprocess.Popen(cmd, env=env, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                                   start_new_session=True)
        timer = threading.Timer(timeout_s, lambda: os.killpg(process.pid, signal.SIGKILL))
        timer.start()
        try:
            _, status, usage = os.wait4(process.pid, 0)
        finally:
            timer.cancel()
        wall = time.perf_counter() - start
        process.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        return {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime, "rc": process.returncode,
                "stdout": out.read().decode(errors="replace"), "stderr": err.read().decode(errors="replace")}


def tree_cpu(pid: int) -> float:
    """CPU seconds so far of a live process and all its descendants (psutil)."""
    total = 0.0
    try:
        root = psutil.Process(pid)
        family = [root] + root.children(recursive=True)
    except psutil.NoSuchProcess:
        return total
    for process in family:
        try:
            times = process.cpu_times()
        except psutil.NoSuchProcess:
            continue
        total += times.user + times.system + times.children_user + times.children_system
    return total


def stage_seconds(stderr: str) -> dict[str, float]:
    found = {}
    for line in stderr.splitlines():
        match = _STAGE_LINE.match(line)
        if match:
            found[match.group(1)] = float(match.group(2))
    return found


def summary(values: list[float]) -> dict[str, float]:
    return {"min": min(values), "median": statistics.median(values), "max": max(values)} if values else {}


# --------------------------------------------------------------------------- ROS probe

class Probe:
    """This run's own ROS node: the time of the first pose frame, and the sim's diagnostics."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # rosidl's loader imports lark (sre_*)
            import rosidl_generator_py  # noqa: F401
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import PointCloud2

        from msgs_py import names, qos

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = Node("palpate_wait_probe", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.frames: list[float] = []
        self.step_ms: list[float] = []
        self.solver_cpu_ms: list[float] = []
        self.since = 0.0
        self.node.create_subscription(PointCloud2, names.PARTICLE_POSES, self._on_poses, qos.POSES_SUBSCRIBER)
        self.node.create_subscription(DiagnosticArray, names.DIAGNOSTICS, self._on_diagnostics, qos.DIAGNOSTICS)

    def _on_poses(self, msg) -> None:
        # A frame of the previous run can still wait in the reader: its stamp tells.
        if msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec >= self.since:
            self.frames.append(time.perf_counter())

    def _on_diagnostics(self, msg) -> None:
        from msgs_py import diagnostics

        for status in msg.status:
            values = diagnostics.values_of(status)
            if "step_ms_mean" in values:
                self.step_ms.append(float(values["step_ms_mean"]))
            if "solver_cpu_ms_mean" in values:
                self.solver_cpu_ms.append(float(values["solver_cpu_ms_mean"]))

    def reset(self, since: float) -> None:
        """Forget what came so far; count only frames stamped at or after ``since`` (epoch s)."""
        self.frames.clear()
        self.step_ms.clear()
        self.since = since

    def spin_until(self, done, timeout_s: float) -> bool:
        deadline = time.perf_counter() + timeout_s
        while not done():
            if time.perf_counter() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.005)
        return True

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def start_up(probe: Probe, args: list[str], env: dict[str, str], *, timeout_s: float = 180.0,
             hold_s: float = 0.0) -> dict[str, Any]:
    """``palpate up ARGS``: seconds to the first pose frame, CPU of the process tree by then,
    the nodes' time line; then (after ``hold_s``) Ctrl-C."""
    with tempfile.TemporaryFile() as log:
        start_wall, start = time.time(), time.perf_counter()
        probe.reset(start_wall)
        bridge = [] if "--no-bridge" in args else ["--set", "bridge.port=0", "--set", "bridge.rerun=none"]
        up = subprocess.Popen([str(BIN / "palpate"), "up", *bridge, *args], env=env, stdout=log,
                              stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
        try:
            ok = probe.spin_until(lambda: probe.frames or up.poll() is not None, timeout_s)
            first = probe.frames[0] - start if ok and probe.frames else None
            cpu = tree_cpu(up.pid)
            result: dict[str, Any] = {"first_pose_s": first, "cpu_s": cpu}
            if first is None:
                log.seek(0)
                raise SystemExit(f"palpate up {' '.join(args)}: no pose frame (exit {up.poll()}):\n"
                                 + log.read().decode(errors="replace")[-3000:])
            if hold_s:
                try:
                    result["hold"] = hold(probe, up, hold_s)
                except (psutil.NoSuchProcess, StopIteration):
                    log.seek(0)
                    raise SystemExit(f"palpate up {' '.join(args)}: the sim exited while measured:\n"
                                     + log.read().decode(errors="replace")[-3000:]) from None
        finally:
            if up.poll() is None:
                up.send_signal(signal.SIGINT)
            try:
                up.wait(timeout=40)
            except subprocess.TimeoutExpired:
                os.killpg(up.pid, signal.SIGKILL)
                up.wait()
        log.seek(0)
        text = log.read().decode(errors="replace")
    result["timeline_s"] = timeline(text, start_wall)
    result["rc"] = up.returncode
    if first is None:
        result["log_tail"] = text[-3000:]
    return result


def timeline(text: str, start_wall: float) -> dict[str, float]:
    marks: dict[str, float] = {}
    for line in text.splitlines():
        match = _LOG_STAMP.match(line.strip())
        if not match:
            continue
        stamp, node, message = float(match.group(1)), match.group(2), match.group(3)
        for key, who, pattern in TIMELINE:
            if key not in marks and node == who and re.search(pattern, message):
                marks[key] = stamp - start_wall
    return marks


def hold(probe: Probe, up: subprocess.Popen, seconds: float) -> dict[str, Any]:
    """Let the set run: the sim process's CPU share over ``seconds`` after 2 s of frames."""
    sim = next(p for p in psutil.Process(up.pid).children(recursive=True)
               if "dual_model_sim.sim_node" in " ".join(p.cmdline()))
    probe.spin_until(lambda: len(probe.frames) > 120, 30.0)
    probe.step_ms.clear()
    probe.solver_cpu_ms.clear()
    before_cpu, before_frames = sim.cpu_times(), len(probe.frames)
    start = time.perf_counter()
    probe.spin_until(lambda: time.perf_counter() - start >= seconds, seconds + 5.0)
    wall = time.perf_counter() - start
    after_cpu = sim.cpu_times()
    used = (after_cpu.user + after_cpu.system) - (before_cpu.user + before_cpu.system)
    return {"window_s": wall, "sim_cpu_share": used / wall, "frames_hz": (len(probe.frames) - before_frames) / wall,
            "step_ms_mean": probe.step_ms[-1] if probe.step_ms else None,
            "solver_cpu_ms_mean": probe.solver_cpu_ms[-1] if probe.solver_cpu_ms else None,
            "threads": sim.num_threads()}


def step_loop(model_path: Path, steps: int = 600) -> float:
    """Mean CPU seconds of one solver step on the model (default ``SolverParams``, as
    ``config/sim.yaml``), in this process; CPU, not wall, so that a loaded machine does
    not inflate it."""
    from dual_model_sim.solver import Simulation
    from msgs_py import codecs, model_file

    sim = Simulation(codecs.model_from_msg(codecs.model_to_msg(model_file.load(model_path))))
    for _ in range(60):
        sim.step()
    start = time.process_time()
    for _ in range(steps):
        sim.step()
    return (time.process_time() - start) / steps


# --------------------------------------------------------------------------- report

def row(name: str, samples: list[dict[str, Any]], loads: list[float], **extra: Any) -> dict[str, Any]:
    walls = [s["wall_s"] for s in samples if s.get("wall_s") is not None]
    cpus = [s["cpu_s"] for s in samples if s.get("cpu_s") is not None]
    return {"case": name, "n": len(samples), "wall_s": summary(walls), "cpu_s": summary(cpus),
            "load_1min": summary(loads), **extra, "samples": samples}


def fmt(stats: dict[str, float]) -> str:
    return f"{stats['min']:.2f} / {stats['median']:.2f} / {stats['max']:.2f}" if stats else "—"


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| command | n | wall s (min / median / max) | CPU s (min / median / max) | load 1 min "
             "(min / median / max) | notes |", "|---|---:|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['case']} | {r['n']} | {fmt(r['wall_s'])} | {fmt(r['cpu_s'])} | "
                     f"{fmt(r['load_1min'])} | {r.get('notes', '')} |")
    return "\n".join(lines)


# --------------------------------------------------------------------------- cases

def case_warm(tmp: Path, env: dict[str, str]) -> dict[str, Any]:
    with Loads() as loads:
        result = run([str(BIN / "palpate"), "warm"], env)
    if result["rc"] != 0:
        raise SystemExit(f"palpate warm failed:\n{result['stderr'][-3000:]}")
    unreached = re.search(r"(\d+) kernels not reached", result["stderr"])
    compiled = re.search(r"warm: (\d+) kernels compiled", result["stdout"])
    return row("palpate warm (empty kernel cache; `make setup` runs it)", [result], loads.samples,
               kernels_compiled=int(compiled.group(1)) if compiled else None,
               kernels_unreached=int(unreached.group(1)) if unreached else 0,
               notes=f"{compiled.group(1) if compiled else '?'} kernels compiled, "
                     f"{unreached.group(1) if unreached else 0} not reached")


def case_first_build(tmp: Path, env: dict[str, str], *, cold: bool, repeat: int) -> dict[str, Any]:
    samples = []
    with Loads() as loads:
        for i in range(repeat):
            cache = Path(tempfile.mkdtemp(prefix="cold-", dir=tmp)) if cold else Path(env["NUMBA_CACHE_DIR"])
            before = cache_files(cache)
            result = run([str(BIN / "palpate"), "build", "phantom", "-o", str(tmp / "phantom.npz")],
                         {**env, "NUMBA_CACHE_DIR": str(cache)})
            if result["rc"] != 0:
                raise SystemExit(f"palpate build phantom failed:\n{result['stderr'][-3000:]}")
            stages = stage_seconds(result["stderr"])
            samples.append({"wall_s": result["wall_s"], "cpu_s": result["cpu_s"],
                            "stage_s": sum(stages.get(k, 0.0) for k in STAGES), "stages": stages,
                            "kernels_compiled": compiled_since(cache, before),
                            "compile_lines": result["stderr"].count("compiling numba kernel")})
            if cold:
                shutil.rmtree(cache, ignore_errors=True)
    stage = summary([s["stage_s"] for s in samples])
    compiled = sorted({s["kernels_compiled"] for s in samples})
    name = ("first `palpate build phantom`, empty kernel cache (before `palpate warm`)" if cold
            else "first `palpate build phantom` after `palpate warm`")
    return row(name, samples, loads.samples, stage_s=stage,
               notes=f"stages {fmt(stage)} s; kernels compiled {compiled}")


def case_ct_build(tmp: Path, env: dict[str, str], repeat: int) -> dict[str, Any]:
    samples = []
    with Loads() as loads:
        for _ in range(repeat):
            result = run([str(BIN / "palpate"), "build", str(CT), "--labels", "205", "-o", str(tmp / "ct.npz")], env)
            if result["rc"] != 0:
                raise SystemExit(f"palpate build {CT} failed:\n{result['stderr'][-3000:]}")
            stages = stage_seconds(result["stderr"])
            # the CLI's last line: load + the stages' wall time (graph and surface overlap) + write
            built = re.search(r"^built .*, ([0-9.]+) s$", result["stdout"], re.MULTILINE)
            inside = float(built.group(1)) if built else sum(stages.values())
            samples.append({"wall_s": result["wall_s"], "cpu_s": result["cpu_s"], "stages": stages,
                            "inside_s": inside, "compile_lines": result["stderr"].count("compiling numba kernel")})
    load = summary([s["stages"].get("load", 0.0) for s in samples])
    stage = summary([s["inside_s"] - s["stages"].get("load", 0.0) - s["stages"].get("write", 0.0)
                     for s in samples])
    rest = summary([s["wall_s"] - s["inside_s"] for s in samples])
    return row("`palpate build ct_train_1002_label.nii.gz --labels 205 -o ct.npz`", samples, loads.samples,
               load_s=load, stage_s=stage, startup_s=rest,
               notes=f"load {fmt(load)} s, stages {fmt(stage)} s (wall: the graph and the surface side by side), "
                     f"start-up and the rest {fmt(rest)} s")


_LOAD_CODE = """
import sys, time
if sys.argv[2] == 'zlib':
    sys.modules['isal'] = None  # volume.py falls back to the standard library's gzip
start = time.perf_counter()
from dual_model_builder import volume
imported = time.perf_counter()
volume.load_volume(sys.argv[1], labels=[205])
print(imported - start, time.perf_counter() - imported)
"""


def case_load(env: dict[str, str], repeat: int) -> list[dict[str, Any]]:
    rows = []
    for reader in ("isal", "zlib"):
        samples = []
        with Loads() as loads:
            for _ in range(repeat):
                result = run([sys.executable, "-c", _LOAD_CODE, str(CT), reader], env)
                if result["rc"] != 0:
                    raise SystemExit(f"load_volume failed:\n{result['stderr'][-3000:]}")
                imported, loaded = map(float, result["stdout"].split())
                samples.append({"wall_s": result["wall_s"], "cpu_s": result["cpu_s"], "import_s": imported,
                                "load_volume_s": loaded})
        load = summary([s["load_volume_s"] for s in samples])
        rows.append(row(f"`load_volume` of MM-WHS 1002 label 205, fresh process, gzip by {reader}", samples,
                        loads.samples, load_volume_s=load, notes=f"load_volume {fmt(load)} s"))
    return rows


def case_up(probe: Probe, env: dict[str, str], name: str, args: list[str], repeat: int, *,
            cached: bool) -> dict[str, Any]:
    if cached:
        start_up(probe, args, env)  # fills the model cache
    samples = []
    with Loads() as loads:
        for _ in range(repeat):
            before = cache_files(Path(env["NUMBA_CACHE_DIR"]))
            result = start_up(probe, args + ([] if cached else ["--no-model-cache"]), env)
            result["kernels_compiled"] = compiled_since(Path(env["NUMBA_CACHE_DIR"]), before)
            result["wall_s"] = result.pop("first_pose_s")
            samples.append(result)
    marks = {key: summary([s["timeline_s"][key] for s in samples if key in s["timeline_s"]])
             for key, _, _ in TIMELINE}
    compiled = sorted({s["kernels_compiled"] for s in samples})
    notes = ", ".join(f"{key} {v['median']:.2f}" for key, v in marks.items() if v) + f"; kernels compiled {compiled}"
    label = "model republished from the cache" if cached else "model built (`--no-model-cache`)"
    return row(f"`palpate up` ({name}) to the first pose, {label}", samples, loads.samples,
               timeline_median_s={k: v.get("median") for k, v in marks.items()}, notes=notes)


def case_sim_cpu(probe: Probe, env: dict[str, str], tmp: Path, repeat: int, window_s: float) -> dict[str, Any]:
    samples = []
    with Loads() as loads:
        for _ in range(repeat):
            result = start_up(probe, ["--no-bridge", "--rate-hz", "60"], env, hold_s=window_s)
            samples.append({"wall_s": None, "cpu_s": None, **result["hold"]})
    model = next(Path(env["PALPATE_MODEL_CACHE"]).glob("model-*.npz"))
    step_s = step_loop(model)
    share = summary([s["sim_cpu_share"] for s in samples])
    hz = summary([s["frames_hz"] for s in samples])
    node_step = [s["step_ms_mean"] for s in samples if s["step_ms_mean"] is not None]
    node_solver = summary([s["solver_cpu_ms_mean"] for s in samples if s["solver_cpu_ms_mean"] is not None])
    ratio = share["median"] / (hz["median"] * step_s)
    # the node's own steps, 16.7 ms apart, cost more CPU than back-to-back ones (a cold core):
    # the overhead of everything else is the share over what those steps took
    in_node = (share["median"] / (hz["median"] * node_solver["median"] * 1e-3)
               if node_solver else float("nan"))
    return row("sim at 60 Hz, 2 100 particles (phantom): CPU share of a core", samples, loads.samples,
               sim_cpu_share=share, node_step_ms_wall=summary(node_step), loop_step_ms_cpu=step_s * 1e3,
               node_solver_cpu_ms=node_solver, cpu_over_step=ratio, cpu_over_node_step=in_node, hz=hz,
               notes=f"CPU {fmt(share)} of a core at {hz['median']:.1f} Hz; its step {step_s * 1e3:.2f} ms CPU "
                     f"back to back (loop here) = {hz['median'] * step_s:.3f} of a core: CPU / step {ratio:.2f}; "
                     f"the node's own steps {fmt(node_solver)} ms CPU each: CPU / those {in_node:.2f} "
                     f"(frame wall {fmt(summary(node_step))} ms)")


def case_errors(env: dict[str, str], repeat: int) -> list[dict[str, Any]]:
    rows = []
    for exe, param in (("palpate-sim", "rate_hz:=-5.0"), ("palpate-bridge", "host:=0.0.0.0"),
                       ("palpate-builder", "particles:=-3")):
        samples = []
        with Loads() as loads:
            for _ in range(repeat):
                result = run([str(BIN / exe), "--ros-args", "-p", param], env, timeout_s=120.0)
                output = result["stdout"] + result["stderr"]
                errors = [line for line in output.splitlines() if line.startswith("[ERROR]")]
                samples.append({"wall_s": result["wall_s"], "cpu_s": result["cpu_s"], "rc": result["rc"],
                                "one_line": len(errors) == 1 and "Traceback" not in output,
                                "line": errors[0] if errors else output.strip().splitlines()[-1:]})
        codes = sorted({s["rc"] for s in samples})
        one = all(s["one_line"] for s in samples)
        rows.append(row(f"`{exe} --ros-args -p {param}` to its error", samples, loads.samples,
                        notes=f"exit {codes}, one [ERROR] line: {one}"))
    return rows


# --------------------------------------------------------------------------- main

def targets(rows: dict[str, Any]) -> str:
    def median(key: str, field: str = "wall_s") -> float | None:
        r = rows.get(key)
        value = r.get(field) if r else None
        return value.get("median") if isinstance(value, dict) else value

    checks = [("first phantom build after set-up: stage time <= 3 s", median("first_warm", "stage_s"), 3.0),
              ("MM-WHS build end to end <= 2.5 s", median("ct_build"), 2.5),
              ("palpate up -> first pose, phantom <= 2 s (model built)", median("up_phantom"), 2.0),
              ("palpate up -> first pose, phantom <= 2 s (model cached)", median("up_phantom_cached"), 2.0),
              ("palpate up -> first pose, MM-WHS <= 4 s (model built)", median("up_ct"), 4.0),
              ("palpate up -> first pose, MM-WHS <= 4 s (model cached)", median("up_ct_cached"), 4.0),
              ("sim CPU at 60 Hz <= 1.3 x its step", median("sim_cpu", "cpu_over_step"), 1.3)]
    lines = ["| target | median | verdict |", "|---|---:|---|"]
    for label, value, limit in checks:
        if value is None:
            lines.append(f"| {label} | — | not measured |")
        else:
            verdict = "met" if value <= limit else f"missed by {value - limit:.2f} ({value / limit:.2f}x)"
            lines.append(f"| {label} | {value:.2f} | {verdict} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=3, help="runs per command (default 3)")
    parser.add_argument("--cold-repeat", type=int, default=1,
                        help="runs of the build with an empty kernel cache (each compiles everything; default 1)")
    parser.add_argument("--window-s", type=float, default=10.0, help="sim CPU measurement window (default 10 s)")
    parser.add_argument("--quick", action="store_true", help="one run each, no MM-WHS, no cold build")
    parser.add_argument("--numba-cache", metavar="DIR", default=None,
                        help="kernel cache for the warm cases (default: a new empty folder, so that "
                             "`palpate warm` is timed from nothing)")
    parser.add_argument("--output", default=str(REPO / "bench" / "results" / "wait.json"))
    args = parser.parse_args()
    repeat = 1 if args.quick else args.repeat
    domain = 202 + os.getpid() % 30
    tmp = Path(tempfile.mkdtemp(prefix="palpate-wait-"))
    numba_cache = Path(args.numba_cache).resolve() if args.numba_cache else tmp / "numba"
    env = env_for(domain, numba_cache=numba_cache, model_cache=tmp / "models", state=tmp / "state")
    for folder in (numba_cache, tmp / "models", tmp / "state"):
        folder.mkdir(parents=True, exist_ok=True)
    have_ct = CT.is_file() and not args.quick
    if not CT.is_file():
        print(f"skipping MM-WHS: {CT} not found", file=sys.stderr)
    rows: dict[str, Any] = {}
    try:
        print(f"palpate warm into {env['NUMBA_CACHE_DIR']} ...", file=sys.stderr, flush=True)
        rows["warm"] = case_warm(tmp, env)
        if not args.quick:
            rows["first_cold"] = case_first_build(tmp, env, cold=True, repeat=args.cold_repeat)
        rows["first_warm"] = case_first_build(tmp, env, cold=False, repeat=repeat)
        if have_ct:
            rows["ct_build"] = case_ct_build(tmp, env, repeat)
            rows["load_isal"], rows["load_zlib"] = case_load(env, repeat)
        probe = Probe(domain)
        try:
            rows["up_phantom"] = case_up(probe, env, "phantom", [], repeat, cached=False)
            rows["up_phantom_cached"] = case_up(probe, env, "phantom", [], repeat, cached=True)
            rows["up_phantom_cached_no_bridge"] = case_up(probe, env, "phantom, --no-bridge", ["--no-bridge"],
                                                          repeat, cached=True)
            if have_ct:
                ct_args = ["--input", str(CT), "--labels", "205"]
                name = "--input ct_train_1002_label.nii.gz --labels 205"
                rows["up_ct"] = case_up(probe, env, name, ct_args, repeat, cached=False)
                rows["up_ct_cached"] = case_up(probe, env, name, ct_args, repeat, cached=True)
            for child in (tmp / "models").glob("model-*.npz"):
                child.unlink()
            rows["sim_cpu"] = case_sim_cpu(probe, env, tmp, repeat, args.window_s)
        finally:
            probe.close()
        for i, r in enumerate(case_errors(env, repeat)):
            rows[f"error_{i}"] = r
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    print(f"\n{os.cpu_count()} cores; Python {platform.python_version()}; load average at the end "
          f"{' '.join(f'{v:.2f}' for v in os.getloadavg())}\n")
    print(table(list(rows.values())))
    print()
    print(targets(rows))
    output = Path(args.output)
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps({"rows": rows, "repeat": repeat, "cpu_count": os.cpu_count(),
                                  "python": platform.python_version(), "quick": args.quick}, indent=2, default=str))
    print(f"\nwrote {output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
