"""The README's "From a plain Python script" example, as written there, in a process of its own:
it publishes joint angles over DDS and ends cleanly on Ctrl-C (exit 0, the driver's counts
logged, no traceback)."""
import re
import subprocess
import sys

from conftest import REPO, stop_process, wait_for


def readme_script() -> str:
    text = (REPO / 'README.md').read_text()
    m = re.search(r'From a plain Python script[^\n]*\n\n```python\n(.*?)```', text, re.S)
    assert m, 'README: no plain Python script'
    return m.group(1)


def test_the_readme_plain_script_runs_and_stops_on_ctrl_c(tmp_path, ros_env):
    import rclpy
    from sensor_msgs.msg import JointState

    script = tmp_path / 'plain.py'
    script.write_text(readme_script())
    log = tmp_path / 'plain.log'
    with open(log, 'w') as out:
        proc = subprocess.Popen([sys.executable, str(script)], env=ros_env, stdout=out,
                                stderr=subprocess.STDOUT, start_new_session=True)
    rclpy.init()
    got = []
    try:
        node = rclpy.create_node('readme_check')
        node.create_subscription(JointState, '/arm/joint_states', got.append, 100)
        assert wait_for(lambda: len(got) >= 10 or proc.poll() is not None, 90,
                        lambda: rclpy.spin_once(node, timeout_sec=0.05)), log.read_text()
        node.destroy_node()
    finally:
        rclpy.shutdown()
        code = stop_process(proc)       # SIGINT, as Ctrl-C
    text = log.read_text()
    assert len(got) >= 10, text
    assert [n[len('right_'):] for n in got[-1].name] == [
        'shoulder_elevation', 'shoulder_direction', 'shoulder_rotation', 'elbow_flexion',
        'forearm_rotation']
    assert code == 0 and 'Traceback' not in text, text
    counts = re.search(r'shutdown: (\d+) good frames', text)
    assert counts and int(counts.group(1)) >= 10, text    # one frame a sensor update at least
