"""``palpate demo``: build, simulate and touch the embedded phantom (or a volume), shown in Rerun.

    palpate demo [--input FILE --labels L ...] [--save demo.rrd | --web | --native]
                 [--duration S] [--script FILE] [--port N] [--particles N]

Starts the builder, sim and bridge nodes as separate processes
(:class:`palpate.launch.NodeSet`, each with its ``config/<node>.yaml``
plus the demo's overrides), lets the bridge play a scripted pull, pin and cut
(``examples/demo_strokes.yaml``) once the model is up, and shows it in Rerun:

- ``--save FILE``: record to an ``.rrd`` and exit when the script is done;
- ``--web``: serve the Rerun web viewer on 127.0.0.1 and print its URL;
- ``--native``: spawn the native viewer;
- none of these: the native viewer when ``$DISPLAY``/``$WAYLAND_DISPLAY`` is
  set; otherwise, on an interactive terminal, the web viewer; otherwise (no
  display and ``$CI`` set or no TTY, e.g. ``make demo`` in a pipeline) it saves
  ``demo.rrd`` and exits by itself after the script.

It prints the touch page's URL (open it to pull the heart yourself) and runs
until Ctrl-C, ``--duration`` seconds, or (when saving) the end of the script.
Progress comes from the nodes' ``/diagnostics``; their logs are kept in a
temporary folder and shown if a node fails.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from msgs_py import names, qos
from msgs_py.diagnostics import values_of
from touch_bridge.script import load_script

from .launch import NodeSet
from .options import add_labels_option

REPO = Path(__file__).resolve().parents[2]
DEFAULT_SCRIPT = REPO / "examples" / "demo_strokes.yaml"
DEFAULT_PAGE_PORT = 8765
#: Upper bound on a self-ending demo (saving), so a pipeline never hangs on it.
MAX_UNATTENDED_S = 900.0
#: A saved recording keeps every n-th frame (30 Hz): ~6 MB a second for the default phantom.
SAVE_EVERY = 2
#: The simulated device's topics (``--device``), as a haptic driver names them.
DEVICE_TOPICS = {"pose_topic": "/palpate_device/pose", "button_topic": "/palpate_device/joy",
                 "force_topic": "/palpate_device/force_command"}
DEVICE_FRAME = "palpate_device"
#: The simulated stylus's ball (its probe), m: the haptic node's ``device.tool_radius`` and the device's script.
DEVICE_TOOL_RADIUS = 0.003
#: How long a self-ending demo waits for the model rebuilt after the script's cut.
CUT_WAIT_S = 20.0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="palpate demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--input", metavar="FILE", help="segmented volume (default: the embedded phantom)")
    add_labels_option(parser, help="label values of the foreground")
    parser.add_argument("--particles", type=int, default=None, help="graph particles (default: config, 2100)")
    parser.add_argument("--phantom-scale", type=float, default=None, help="phantom grid scale (default 1.0)")
    view = parser.add_mutually_exclusive_group()
    view.add_argument("--save", metavar="FILE", help="record to an .rrd file; exit after the script")
    view.add_argument("--web", action="store_true", help="serve the Rerun web viewer on 127.0.0.1")
    view.add_argument("--native", action="store_true", help="spawn the native Rerun viewer")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds (default: Ctrl-C, or the end of the script when saving)")
    parser.add_argument("--script", metavar="FILE", default=str(DEFAULT_SCRIPT),
                        help="scripted strokes (default: examples/demo_strokes.yaml)")
    parser.add_argument("--port", type=int, default=DEFAULT_PAGE_PORT,
                        help=f"touch page port (default {DEFAULT_PAGE_PORT}; a free one if taken)")
    parser.add_argument("--device", action="store_true",
                        help="also play a simulated haptic device (touch_bridge.sim_device_node): its probe "
                             "presses the heart 2 mm and slides, then it grabs and pulls it, pins it, and feels "
                             "the force at 1 kHz")
    parser.add_argument("--rerun-every", type=int, default=None,
                        help=f"log every n-th frame to Rerun (default 1; {SAVE_EVERY} when saving)")
    return parser


def choose_view(args: argparse.Namespace, env: dict[str, str] | None = None,
                interactive: bool | None = None) -> tuple[str, str | None, bool]:
    """(rerun mode, save path, exit after the script) for the options and this machine."""
    env = dict(os.environ if env is None else env)
    interactive = sys.stdin.isatty() if interactive is None else interactive
    if args.save:
        return "save", str(Path(args.save).expanduser().resolve()), True
    if args.web:
        return "serve", None, False
    if args.native:
        return "spawn", None, False
    if env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"):
        return "spawn", None, False
    if interactive and not env.get("CI"):
        return "serve", None, False
    return "save", str(Path("demo.rrd").resolve()), True


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def overrides_for(args: argparse.Namespace, mode: str, save_path: str | None) -> dict[str, dict[str, Any]]:
    """Parameter overrides of the three nodes."""
    # Each demo starts from the uncut model: its script cuts, and a cut history kept from
    # the last demo would be restored (a user's builder keeps it in $XDG_STATE_HOME/palpate).
    builder: dict[str, Any] = {"state_dir": ""}
    if args.input:
        builder["input_path"] = str(Path(args.input).expanduser().resolve())
    if args.labels:
        builder["labels"] = list(args.labels)
    if args.particles is not None:
        builder["particles"] = int(args.particles)
    if args.phantom_scale is not None:
        builder["phantom_scale"] = float(args.phantom_scale)
    port = args.port if args.port and _port_free(args.port) else 0
    bridge: dict[str, Any] = {"port": port, "rerun": mode, "script_path": str(Path(args.script).resolve())}
    if save_path:
        bridge["rerun_save_path"] = save_path
    if args.device:
        bridge.update({f"device.{name}": value for name, value in DEVICE_TOPICS.items()})
        bridge.update({"device.frame_id": DEVICE_FRAME, "device.force_on_start": True,
                       "device.tool_radius": DEVICE_TOOL_RADIUS})
    if args.rerun_every is not None:
        bridge["rerun_every"] = int(args.rerun_every)
    elif mode == "save":
        bridge["rerun_every"] = SAVE_EVERY
    out = {"builder": builder, "sim": {}, "bridge": bridge}
    return {name: values for name, values in out.items() if values}


class _Watcher:
    """Reads /diagnostics in this process: build progress, bridge URLs, script state."""

    def __init__(self) -> None:
        self._rclpy = rclpy
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = Node("palpate_demo", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.statuses: dict[str, tuple[str, dict[str, str]]] = {}
        self.node.create_subscription(DiagnosticArray, names.DIAGNOSTICS, self._on_diagnostics, qos.DIAGNOSTICS)

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            self.statuses[status.name] = (status.message, values_of(status))

    def spin(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=max(0.0, min(0.05, deadline - time.monotonic())))

    def bridge(self) -> dict[str, str] | None:
        for name, (_, values) in self.statuses.items():
            if name.endswith(": bridge"):
                return values
        return None

    def close(self) -> None:
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.executor.shutdown()
        self._rclpy.try_shutdown(context=self.context)


def _start_device(save_path: str | None) -> subprocess.Popen:
    """The simulated device in its own process; it plays its script twice and writes the
    forces it felt beside the recording (``<demo>.device.json``)."""
    record = (str(Path(save_path).with_suffix(".device.json")) if save_path else "")
    args = [sys.executable, "-m", "touch_bridge.sim_device_node", "--ros-args",
            "-p", f"pose_topic:={DEVICE_TOPICS['pose_topic']}", "-p", f"button_topic:={DEVICE_TOPICS['button_topic']}",
            "-p", f"force_topic:={DEVICE_TOPICS['force_topic']}", "-p", f"frame_id:={DEVICE_FRAME}",
            "-p", f"tool_radius:={DEVICE_TOOL_RADIUS!r}", "-p", "loops:=2"] + (
                ["-p", f"record_path:={record}"] if record else [])
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")}
    print(f"palpate demo: simulated haptic device: press 2 mm with a {DEVICE_TOOL_RADIUS * 1e3:g} mm probe, slide, "
          "grab, pull, pin (twice)", flush=True)
    return subprocess.Popen(args, env=env)


def demo(argv: Sequence[str] | None = None) -> int:
    """Run the demo (see the module docstring). Returns 0 on a clean stop, 1 if a node failed, 2 on bad options."""
    parser = _parser()
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.duration is not None and not args.duration > 0:
        parser.error("--duration must be > 0")
    if not Path(args.script).is_file():
        parser.error(f"--script {args.script!r} is not a file")
    if args.input and not Path(args.input).exists():
        parser.error(f"--input {args.input!r} does not exist")
    try:
        script = load_script(args.script)
    except ValueError as error:
        print(f"palpate demo: error: {error}", file=sys.stderr)
        return 2
    mode, save_path, exit_after_script = choose_view(args)
    overrides = overrides_for(args, mode, save_path)
    source = args.input or "the embedded phantom"
    how = {"save": f"recording to {save_path}", "serve": "Rerun web viewer on 127.0.0.1",
           "spawn": "native Rerun viewer"}[mode]
    print(f"palpate demo: {source}; {how}; script {args.script} ({script.duration:.1f} s)", flush=True)

    stop: list[int] = []
    previous = {sig: signal.signal(sig, lambda signum, frame: stop.append(signum))
                for sig in (signal.SIGINT, signal.SIGTERM)}
    nodes = NodeSet(("builder", "sim", "bridge"), overrides=overrides)
    watcher = None
    failed: dict[str, int] = {}
    started = time.monotonic()
    device = None
    try:
        nodes.start()
        if args.device:
            device = _start_device(save_path)
        watcher = _Watcher()
        limit = args.duration if args.duration is not None else (MAX_UNATTENDED_S if exit_after_script else None)
        printed_urls = False
        last_progress = ""
        done_at = None
        version_at_start = None
        cuts = sum(1 for c in script.commands if c.op == "cut")
        while not stop:
            watcher.spin(0.2)
            failed = nodes.wait(timeout_s=0.0)
            if failed:
                break
            for name, (message, _) in watcher.statuses.items():
                if name.endswith(": build") or "builder" in name:
                    if message and message != last_progress:
                        last_progress = message
                        print(f"  builder: {message}", flush=True)
            bridge = watcher.bridge()
            if bridge is not None and not printed_urls and bridge.get("page_url"):
                printed_urls = True
                print(f"palpate demo: touch page  {bridge['page_url']}", flush=True)
                if bridge.get("rerun_url"):
                    print(f"palpate demo: Rerun viewer {bridge['rerun_url']}", flush=True)
                if bridge.get("rerun_input_url"):
                    print(f"palpate demo: Rerun viewer, clicks grab the heart {bridge['rerun_input_url']}",
                          flush=True)
            if bridge is not None and bridge.get("script") == "playing" and version_at_start is None:
                version_at_start = bridge.get("model_version")
            if bridge is not None and bridge.get("script") == "done" and done_at is None:
                done_at = time.monotonic()
                print("palpate demo: scripted pull, pin and cut played"
                      + (" - stopping" if exit_after_script and args.duration is None else
                         "; pull the heart on the touch page, Ctrl-C stops"), flush=True)
            if exit_after_script and args.duration is None and done_at is not None and \
                    (device is None or device.poll() is not None):
                # after a cut, wait (bounded) for the rebuilt model to show up in the recording
                rebuilt = not cuts or (bridge or {}).get("model_version") != version_at_start
                waited = time.monotonic() - done_at
                if (rebuilt and waited > 1.0) or waited > CUT_WAIT_S:
                    if cuts and not rebuilt:
                        print(f"palpate demo: no rebuilt model {CUT_WAIT_S:.0f} s after the cut", flush=True)
                    break
            if limit is not None and time.monotonic() - started >= limit:
                break
    finally:
        if device is not None:
            device.send_signal(signal.SIGINT)
            device.wait(timeout=5.0)
        if watcher is not None:
            watcher.close()
        codes = nodes.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if failed:
        print(f"palpate demo: node(s) exited on their own: {failed}", file=sys.stderr)
        for name in failed:
            print(f"--- {name} output ---\n{nodes.saved_output(name)[-4000:]}", file=sys.stderr)
        return 1
    if save_path:
        print(f"palpate demo: saved {save_path} (open it with: rerun {save_path})")
    print(f"palpate demo: stopped after {time.monotonic() - started:.0f} s ({codes})", flush=True)
    return 0


def main() -> int:
    return demo()


if __name__ == "__main__":
    sys.exit(main())
