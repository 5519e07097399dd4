"""SIGINT / SIGTERM stop a node between callbacks, never inside one (``nodes.spin.run_node``).

A node process runs a callback that writes a bag for 2 s in pure Python; the signal arrives in
the middle of it. With rclpy's own handler Python raised ``KeyboardInterrupt`` wherever the
callback was, which once tore an MCAP chunk behind a complete ``metadata.yaml`` (the
``sim_node`` SIGINT test failed in CI so). Here the callback must finish, the bag close
complete, and the process exit 0; a second signal ends the process at once instead.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

pytest.importorskip('rclpy')
pytest.importorskip('tmaml_msgs')

from ros_helpers import fresh_domain_id  # noqa: E402

from intersection_sim.bags import read_bag  # noqa: E402
from tmaml_planner.cli.launcher import isolated_env  # noqa: E402

pytestmark = pytest.mark.ros
ROOT = Path(__file__).resolve().parents[1]

BUSY_NODE = textwrap.dedent("""
    import sys
    import time

    from rclpy.node import Node
    from rclpy.serialization import serialize_message

    from intersection_sim.bags import BagWriter
    from intersection_sim.nodes.spin import run_node
    from tmaml_msgs.msg import AccelCommand


    class BusyNode(Node):
        def __init__(self):
            super().__init__('busy_node')
            self.bag = BagWriter(sys.argv[1], chunk_size=4096).open()
            self.timer = self.create_timer(0.01, self.work)

        def work(self):
            self.timer.cancel()
            print('busy', flush=True)
            raw = serialize_message(AccelCommand(acceleration=1.0))
            end = time.monotonic() + 2.0
            while time.monotonic() < end:
                self.bag.write('accel_cmd', raw, time.time_ns())
            print('done', flush=True)

        def destroy_node(self):
            self.bag.close()
            super().destroy_node()


    run_node(BusyNode, None, name='busy_node', package='intersection_sim')
""")


def _start(tmp_path: Path) -> tuple[subprocess.Popen[str], Path]:
    script = tmp_path / 'busy_node.py'
    script.write_text(BUSY_NODE)
    env = isolated_env(fresh_domain_id())
    src = [str(ROOT / 'ros2_ws' / 'src' / p) for p in ('intersection_sim', 'tmaml_planner')]
    env['PYTHONPATH'] = os.pathsep.join([*src, env.get('PYTHONPATH', '')])
    bag = tmp_path / 'bag'
    proc = subprocess.Popen([sys.executable, str(script), str(bag)], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], 0.5)
        if ready and proc.stdout.readline().strip() == 'busy':
            return proc, bag
        if proc.poll() is not None:
            break
    proc.kill()
    pytest.fail(f'the busy node did not start its callback: {proc.communicate()[1]}')


@pytest.mark.timeout(60)
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_a_signal_inside_a_callback_stops_the_node_after_it(tmp_path: Path, sig: int) -> None:
    proc, bag = _start(tmp_path)
    time.sleep(0.5)                 # well inside the 2 s callback
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert out.strip() == 'done', err            # the callback ran to its end
    assert f'{signal.Signals(sig).name} received: stopping' in err
    assert 'Traceback' not in err, err
    got = read_bag(bag)
    assert got.complete and got.warnings == []
    assert len(got.messages['accel_cmd']) > 100


@pytest.mark.timeout(60)
def test_a_second_signal_ends_the_process_at_once(tmp_path: Path) -> None:
    proc, bag = _start(tmp_path)
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    time.sleep(0.3)                 # the first one is pending: the callback is still running
    assert proc.poll() is None
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGINT       # the default action: no clean-up
    assert 'done' not in out
    assert not (bag / 'metadata.yaml').exists()
    got = read_bag(bag)                            # truncated, recovered up to a chunk
    assert not got.complete and len(got.warnings) == 1
