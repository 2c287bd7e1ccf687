"""The core never imports rclpy: it must run (and be tested) without ROS."""
import ast
from pathlib import Path

CORE = Path(__file__).resolve().parent.parent / 'wimu_ros' / 'core'


def test_core_has_no_rclpy_import():
    offenders = []
    for path in sorted(CORE.rglob('*.py')):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for n in names:
                if n.split('.')[0] in ('rclpy', 'rosidl_runtime_py', 'sensor_msgs', 'geometry_msgs'):
                    offenders.append(f'{path.name}:{node.lineno} imports {n}')
    assert offenders == []
    assert len(list(CORE.glob('*.py'))) >= 3
