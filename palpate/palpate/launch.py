"""``palpate up``: start the node set (builder, sim, bridge) as separate processes.

Each node runs as ``python -m <module> --ros-args --params-file config/<node>.yaml``
(plus a second parameter file holding per-node overrides, which wins), in its own
process group, so that :meth:`NodeSet.stop` can end the node and anything it started:
SIGINT first (rclpy shuts down cleanly on it), then SIGTERM, then SIGKILL, each with a
deadline.  This module imports no rclpy; the nodes do.

``palpate up`` keeps the models its builder made in :func:`model_cache_dir`, one file per
input and build options (the builder's ``output_path``): started again on the same input,
the builder republishes the file instead of building (the builder compares the file's
record of its parameters and input with its own, and rebuilds on any difference), and
the first pose comes seconds sooner (MM-WHS 1002: the build is ~3 s of the ~6 s to the
first pose).

Example
-------
>>> with NodeSet(["builder", "sim"], overrides={"builder": {"particles": 300}}) as nodes:
...     nodes.wait_running(timeout_s=5.0)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping, MutableMapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import yaml

from msgs_py import names

from .options import add_labels_option

__all__ = ["MODEL_CACHE_KEEP", "NODES", "NodeSet", "NodeSpec", "cached_model_path", "config_dir",
           "model_cache_dir", "up"]

#: Models kept in the model cache of ``palpate up``, the most recently used (a few MB each).
MODEL_CACHE_KEEP = 8


@dataclass(frozen=True)
class NodeSpec:
    """How one node of the set is started."""

    module: str        #: ``python -m`` entry point
    config: str        #: parameter file name in the config folder
    node_name: str     #: ROS node name: the key of the parameter file


NODES: dict[str, NodeSpec] = {
    "builder": NodeSpec("dual_model_builder.builder_node", "builder.yaml", names.BUILDER_NODE),
    "sim": NodeSpec("dual_model_sim.sim_node", "sim.yaml", names.SIM_NODE),
    "bridge": NodeSpec("touch_bridge.bridge_node", "bridge.yaml", names.BRIDGE_NODE),
}

_REPO_CONFIG = Path(__file__).resolve().parents[2] / "config"


def config_dir() -> Path:
    """The folder of the node parameter files.

    ``$PALPATE_CONFIG`` if set, else the source tree's ``config/``, else an installed
    ``share/palpate/config`` (colcon install).
    """
    env = os.environ.get("PALPATE_CONFIG")
    if env:
        return Path(env)
    if _REPO_CONFIG.is_dir():
        return _REPO_CONFIG
    prefix = Path(sys.prefix) / "share" / "palpate" / "config"
    try:
        from ament_index_python.packages import get_package_share_directory

        prefix = Path(get_package_share_directory("palpate")) / "config"
    except Exception:  # noqa: BLE001 - no ament index: fall back to sys.prefix
        pass
    return prefix


#: Fast DDS profile for one machine (in the config folder): announce every 250 ms.
DISCOVERY_PROFILE = "fastdds_localhost.xml"
_PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def discovery_profile(env: Mapping[str, str], config: Path) -> Path | None:
    """The Fast DDS profile the nodes get: ``config/fastdds_localhost.xml`` when discovery
    stays on this machine and no profile is set (a user's own profile wins).

    Under LOCALHOST discovery a participant that joins after another is found at the older
    one's next periodic announcement (3 s by default): a restarted node, or one started
    after a subscriber, waited 0.2-3.3 s for its first message; 250 ms announcements bound
    it at ~0.3 s (docs/ros.md, "Discovery on one machine")."""
    if env.get("ROS_AUTOMATIC_DISCOVERY_RANGE") != "LOCALHOST" or any(env.get(k) for k in _PROFILE_VARIABLES):
        return None
    path = config / DISCOVERY_PROFILE
    return path if path.is_file() else None


def use_discovery_profile(env: MutableMapping[str, str], config: Path) -> None:
    """Set ``FASTRTPS_DEFAULT_PROFILES_FILE`` in ``env`` to :func:`discovery_profile`, if any."""
    profile = discovery_profile(env, config)
    if profile is not None:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile)


def model_cache_dir() -> Path:
    """The folder of the models ``palpate up`` built: ``$PALPATE_MODEL_CACHE``, else
    ``$XDG_CACHE_HOME/palpate/models``, else ``~/.cache/palpate/models``."""
    env = os.environ.get("PALPATE_MODEL_CACHE")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "palpate" / "models"


def cached_model_path(builder: Mapping[str, Any], cache: str | os.PathLike | None = None, *,
                      keep: int = MODEL_CACHE_KEEP) -> Path:
    """The cache file of the builder started with ``builder`` overrides (input, labels, ...).

    The folder is created; its files beyond the ``keep`` most recently used ones are
    removed, and the returned file, if there, is marked used.
    """
    if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
        raise ValueError(f"keep must be an integer >= 1, got {keep!r}")
    folder = Path(cache) if cache is not None else model_cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha256(json.dumps(dict(builder), sort_keys=True, default=str).encode()).hexdigest()
    path = folder / f"model-{digest[:16]}.npz"
    if path.is_file():
        os.utime(path)
    files = sorted(folder.glob("model-*.npz"), key=lambda p: p.stat().st_mtime, reverse=True)
    for old in [p for p in files if p != path][keep - 1:]:
        old.unlink(missing_ok=True)
    return path


def _signal_group(process: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(process.pid, sig)  # the process and whatever it started
    except ProcessLookupError:
        pass


def _wait_all(processes: list[subprocess.Popen], deadline: float) -> list[subprocess.Popen]:
    left = list(processes)
    while left and time.monotonic() < deadline:
        left = [p for p in left if p.poll() is None]
        if left:
            time.sleep(0.05)
    return [p for p in left if p.poll() is None]


def stop_process_groups(processes: list[subprocess.Popen], timeout_s: float) -> None:
    """SIGINT, then SIGTERM, then SIGKILL to each process's group (each started in a session
    of its own), each phase with a deadline; afterwards no process of any group is left."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        alive = [p for p in processes if p.poll() is None]
        if not alive:
            break
        for process in alive:
            _signal_group(process, sig)
        _wait_all(alive, time.monotonic() + (timeout_s if sig != signal.SIGKILL else 5.0))
    for process in processes:
        # Children that outlived their process (same process group) go too.
        _signal_group(process, signal.SIGKILL)
        if process.poll() is None:
            process.wait(timeout=5.0)


class NodeSet:
    """A context manager that runs named nodes as separate processes.

    Parameters
    ----------
    nodes : iterable of str
        Names from :data:`NODES` (``"builder"``, ``"sim"``, ``"bridge"``), started in
        this order.
    overrides : mapping, optional
        ``{node: {parameter: value}}``; written to a parameter file given after the
        node's config file, so it wins.  Values keep their YAML type (lists, ints,
        floats, strings, bools).
    config : path, optional
        Folder holding ``<node>.yaml``; default :func:`config_dir`.
    log_dir : path, optional
        Write each node's stdout+stderr to ``<log_dir>/<node>.log``.  Default: a
        temporary folder (see :meth:`output`); pass ``inherit=True`` to share this
        process's terminal instead.
    inherit : bool
        Let the nodes write to this process's stdout/stderr.
    env : mapping, optional
        Extra environment variables.  ``ROS_AUTOMATIC_DISCOVERY_RANGE`` defaults to
        ``LOCALHOST``.
    python : str
        Interpreter that runs the nodes (default: this one).
    stop_timeout_s : float
        Default deadline of each stop phase (SIGINT, then SIGTERM, then SIGKILL).
    extra_args : mapping, optional
        ``{node: [args]}`` appended to the node's command line after ``--ros-args``
        (e.g. ``["--log-level", "debug"]``).
    """

    def __init__(self, nodes: Iterable[str] = ("builder", "sim", "bridge"), *,
                 overrides: Mapping[str, Mapping[str, Any]] | None = None,
                 config: str | os.PathLike | None = None, log_dir: str | os.PathLike | None = None,
                 inherit: bool = False, env: Mapping[str, str] | None = None,
                 python: str = sys.executable, stop_timeout_s: float = 10.0,
                 extra_args: Mapping[str, Sequence[str]] | None = None) -> None:
        self.names = list(nodes)
        unknown = [n for n in self.names if n not in NODES]
        if unknown:
            raise ValueError(f"unknown node(s) {unknown}; known: {sorted(NODES)}")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"a node is named twice in {self.names}")
        self.overrides = {k: dict(v) for k, v in (overrides or {}).items()}
        stray = sorted(set(self.overrides) - set(self.names))
        if stray:
            raise ValueError(f"overrides for node(s) {stray} that are not started")
        self.extra_args = {k: list(v) for k, v in (extra_args or {}).items()}
        if not stop_timeout_s > 0:
            raise ValueError(f"stop_timeout_s must be > 0, got {stop_timeout_s}")
        self.config = Path(config) if config is not None else config_dir()
        for name in self.names:
            path = self.config / NODES[name].config
            if not path.is_file():
                raise ValueError(f"parameter file of node {name!r} not found: {path}")
        self.inherit = inherit
        self._tmp: tempfile.TemporaryDirectory | None = None
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self.env = dict(os.environ)
        self.env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        self.env.setdefault("PYTHONUNBUFFERED", "1")
        self.env.update(env or {})
        use_discovery_profile(self.env, self.config)
        self.python = python
        self.stop_timeout_s = float(stop_timeout_s)
        self.processes: dict[str, subprocess.Popen] = {}
        self._logs: dict[str, IO[bytes]] = {}
        self.returncodes: dict[str, int] = {}

    # ------------------------------------------------------------------ start

    def command(self, name: str, params_files: Sequence[Path] = ()) -> list[str]:
        """The command line that starts node ``name``."""
        spec = NODES[name]
        cmd = [self.python, "-m", spec.module, "--ros-args",
               "--params-file", str(self.config / spec.config)]
        for path in params_files:
            cmd += ["--params-file", str(path)]
        return cmd + self.extra_args.get(name, [])

    def start(self) -> "NodeSet":
        """Start every node (each in its own process group). Returns ``self``."""
        if self.processes:
            raise RuntimeError("the node set is already started")
        self._tmp = tempfile.TemporaryDirectory(prefix="palpate-up-")
        work = Path(self._tmp.name)
        if self.log_dir is None and not self.inherit:
            self.log_dir = work
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        try:
            for name in self.names:
                extra = []
                if self.overrides.get(name):
                    path = work / f"{name}.overrides.yaml"
                    node_name = NODES[name].node_name
                    path.write_text(yaml.safe_dump({node_name: {"ros__parameters": self.overrides[name]}}))
                    extra.append(path)
                out: Any = None
                if self.log_dir is not None and not self.inherit:
                    out = self._logs[name] = open(self.log_dir / f"{name}.log", "wb")
                self.processes[name] = subprocess.Popen(
                    self.command(name, extra), env=self.env, stdin=subprocess.DEVNULL, stdout=out,
                    stderr=subprocess.STDOUT if out is not None else None, start_new_session=True)
        except BaseException:
            self.stop()
            raise
        return self

    def __enter__(self) -> "NodeSet":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ watch

    def poll(self) -> dict[str, int | None]:
        """``{node: returncode or None while running}``."""
        return {name: process.poll() for name, process in self.processes.items()}

    def running(self) -> bool:
        """True while every node is running."""
        return bool(self.processes) and all(code is None for code in self.poll().values())

    def exited(self) -> dict[str, int]:
        """Nodes that have exited, with their return codes."""
        return {name: code for name, code in self.poll().items() if code is not None}

    def output(self, name: str) -> str:
        """What node ``name`` wrote so far (empty when it writes to the terminal)."""
        if self.log_dir is None or self.inherit:
            return ""
        path = self.log_dir / f"{name}.log"
        if not path.is_file():
            return self.saved_output(name)
        handle = self._logs.get(name)
        if handle is not None and not handle.closed:
            handle.flush()
        return path.read_text(errors="replace") if path.is_file() else ""

    def wait(self, *, timeout_s: float | None = None, poll_s: float = 0.1) -> dict[str, int]:
        """Block until a node exits (or the timeout passes); the nodes that exited."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            gone = self.exited()
            if gone or (deadline is not None and time.monotonic() >= deadline):
                return gone
            time.sleep(poll_s)

    # ------------------------------------------------------------------ stop

    def stop(self, *, timeout_s: float | None = None) -> dict[str, int]:
        """Stop every node: SIGINT, then SIGTERM, then SIGKILL, each phase with a deadline.

        Returns ``{node: returncode}``.  Afterwards no process of any node's group is left.
        """
        stop_process_groups(list(self.processes.values()),
                            self.stop_timeout_s if timeout_s is None else float(timeout_s))
        self.returncodes.update({name: p.returncode for name, p in self.processes.items()})
        for handle in self._logs.values():
            handle.close()
        if self._tmp is not None and self.log_dir is not None and \
                Path(self._tmp.name) == self.log_dir:
            # Keep the logs readable after stop: copy them into memory first.
            self._saved_logs = {name: (self.log_dir / f"{name}.log").read_text(errors="replace")
                                for name in self.processes if (self.log_dir / f"{name}.log").is_file()}
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
        return dict(self.returncodes)

    def saved_output(self, name: str) -> str:
        """A node's output after :meth:`stop` (when it wrote to the temporary log folder)."""
        return getattr(self, "_saved_logs", {}).get(name, "")


# --------------------------------------------------------------------------- palpate up


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="palpate up", description="Start the builder, sim and bridge nodes as processes "
        "with their config/<node>.yaml; Ctrl-C or SIGTERM stops them all.")
    parser.add_argument("--input", metavar="FILE", default=None,
                        help="segmented volume for the builder (default: the embedded phantom)")
    add_labels_option(parser, help="label values that form the foreground (default: every non-zero voxel)")
    parser.add_argument("--image", metavar="FILE", default=None,
                        help="the CT/MR the labels were drawn on (same grid): the touch page shows its slices")
    parser.add_argument("--particles", type=int, default=None, help="target number of graph particles")
    parser.add_argument("--output", metavar="FILE", default=None,
                        help="builder saves the model here (and republishes it on restart); default: "
                             "a file in the model cache (see --no-model-cache)")
    parser.add_argument("--no-model-cache", action="store_true",
                        help="build the model even if this input was built before (the cache is "
                             "$PALPATE_MODEL_CACHE or $XDG_CACHE_HOME/palpate/models)")
    parser.add_argument("--rate-hz", type=float, default=None, help="sim step and publish rate")
    parser.add_argument("--no-bridge", action="store_true", help="start only the builder and the sim")
    parser.add_argument("--record", metavar="OUT.mcap", default=None,
                        help="record the run as a ROS 2 MCAP file (palpate record, started first, stopped last)")
    parser.add_argument("--config", metavar="DIR", default=None,
                        help="folder of builder.yaml/sim.yaml/bridge.yaml (default: the project's config/)")
    parser.add_argument("--set", metavar="NODE.PARAM=VALUE", action="append", default=[],
                        help="override a parameter, e.g. --set sim.solver.damping=5 (value parsed as YAML)")
    return parser


def _overrides(args: argparse.Namespace, started: list[str]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {name: {} for name in started}
    if args.input is not None:
        out["builder"]["input_path"] = str(Path(args.input).expanduser().resolve())
    if args.labels is not None:
        out["builder"]["labels"] = list(args.labels)
    if args.image is not None:
        image = str(Path(args.image).expanduser().resolve())
        if not Path(image).exists():
            raise ValueError(f"--image {args.image}: file not found")
        for node in ("builder", "bridge"):
            if node in out:
                out[node]["image_path"] = image
    if args.particles is not None:
        out["builder"]["particles"] = int(args.particles)
    if args.output is not None:
        out["builder"]["output_path"] = str(Path(args.output).expanduser().resolve())
    if args.rate_hz is not None:
        out["sim"]["rate_hz"] = float(args.rate_hz)
    for item in args.set:
        key, sep, text = item.partition("=")
        node, dot, param = key.partition(".")
        if not sep or not dot or not param:
            raise ValueError(f"--set wants NODE.PARAM=VALUE, got {item!r}")
        if node not in out:
            raise ValueError(f"--set {item!r}: node {node!r} is not started ({', '.join(started)})")
        out[node][param] = yaml.safe_load(text)
    return {name: values for name, values in out.items() if values}


def up(argv: Sequence[str] | None = None) -> int:
    """Run ``palpate up``: start the node set, wait for Ctrl-C/SIGTERM or a node's exit, stop.

    Returns 0 after a requested stop, 1 if a node exited on its own, 2 on bad arguments.
    """
    args = _parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    started = ["builder", "sim"] + ([] if args.no_bridge else ["bridge"])
    try:
        overrides = _overrides(args, started)
        builder = overrides.setdefault("builder", {})
        if not args.no_model_cache and "output_path" not in builder:
            try:
                # the image is only checked and shown: the same labels make the same model
                key = {**{k: v for k, v in builder.items() if k != "image_path"},
                       "config": str(Path(args.config or config_dir()).resolve())}
                builder["output_path"] = str(cached_model_path(key))
            except OSError as error:  # a cache only saves time: build without it
                print(f"palpate up: no model cache ({error.strerror or error}: {error.filename})",
                      file=sys.stderr)
        nodes = NodeSet(started, overrides={k: v for k, v in overrides.items() if v}, config=args.config,
                        inherit=True)
        if args.record is not None and not Path(args.record).resolve().parent.is_dir():
            raise ValueError(f"--record: folder {Path(args.record).resolve().parent} of {args.record} "
                             "does not exist")
    except ValueError as error:
        print(f"palpate up: error: {error}", file=sys.stderr)
        return 2

    stop_requested: list[int] = []

    def _request_stop(signum: int, frame: object) -> None:
        stop_requested.append(signum)

    previous = {sig: signal.signal(sig, _request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    recorder: subprocess.Popen | None = None
    try:
        if args.record is not None:  # first, so that it holds the run from its first message
            recorder = subprocess.Popen([nodes.python, "-m", "palpate.record", args.record], env=nodes.env,
                                        stdin=subprocess.DEVNULL, start_new_session=True)
        nodes.start()
        print(f"palpate up: started {', '.join(f'{n} (pid {p.pid})' for n, p in nodes.processes.items())}"
              f"{f', recorder (pid {recorder.pid})' if recorder else ''}; Ctrl-C stops", file=sys.stderr, flush=True)
        gone: dict[str, int] = {}
        while not stop_requested and not gone:
            gone = nodes.wait(timeout_s=0.2)
            if recorder is not None and recorder.poll() is not None:
                gone["recorder"] = recorder.returncode
    finally:
        codes = nodes.stop()
        if recorder is not None:  # after the nodes: SIGINT closes its file (summary and footer)
            stop_process_groups([recorder], nodes.stop_timeout_s)
            codes["recorder"] = recorder.returncode
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if gone and not stop_requested:
        print(f"palpate up: node(s) exited on their own: {gone}; stopped the rest ({codes})",
              file=sys.stderr)
        return 1
    print(f"palpate up: stopped ({codes})", file=sys.stderr)
    return 0


def main() -> int:
    return up()


if __name__ == "__main__":
    sys.exit(main())
