"""ament_python package: installs with colcon (ROS 2 workspace) or pip."""
import glob
import os
import sys

from setuptools import find_packages, setup

PACKAGE = 'wimu_ros'
NODES = {
    'driver': 'wimu_ros.nodes.driver:main',
    'orientation': 'wimu_ros.nodes.orientation:main',
    'joint_angles': 'wimu_ros.nodes.joint_angles:main',
    'lab': 'wimu_ros.nodes.lab:main',
    'calibrate': 'wimu_ros.nodes.calibrate:main',
    'simulator': 'wimu_ros.nodes.simulator:main',
}

# `ros2 run wimu_ros driver` runs lib/wimu_ros/driver (colcon, setup.cfg's
# install_scripts); pip users get the same programs as wimu-driver, ... and
# the short names only where they live in lib/wimu_ros, not on PATH.
console_scripts = [f'wimu-{name} = {target}' for name, target in NODES.items()]
console_scripts.append('wimu = wimu_ros.cli:main')
PIP_BUILD = any(cmd in sys.argv for cmd in ('bdist_wheel', 'editable_wheel', 'dist_info'))
if not PIP_BUILD:
    console_scripts += [f'{name} = {target}' for name, target in NODES.items()]


def tree(src):
    """data_files entries that install the folder src below share/wimu_ros."""
    out = {}
    for path in glob.glob(os.path.join(src, '**', '*'), recursive=True):
        if os.path.isfile(path):
            out.setdefault(os.path.join('share', PACKAGE, os.path.dirname(path)), []).append(path)
    return sorted(out.items())


setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    package_data={PACKAGE: ['data/*']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        *tree('config'),
        *tree('msg_defs'),
    ],
    install_requires=['numpy', 'scipy', 'pyserial', 'PyYAML', 'rosbags', 'vqf', 'matplotlib'],
    python_requires='>=3.10',
    zip_safe=True,
    maintainer='wimu_ros developers',
    maintainer_email='dev@wimu.local',
    description='WIMU wearable inertial motion capture: live human arm joint angles for ROS 2',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={'console_scripts': console_scripts},
)
