"""One ament_python package, `dhc_ros`, holding the three Python packages of the stack.

The same tree installs with `pip install -e .` and builds with colcon on a ROS 2 Jazzy
install (setup.cfg puts the entry points where `ros2 run dhc_ros <tool>` finds them).
"""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "dhc_ros"
# requirements.txt's runtime part, pin for pin (test/test_package_install.py checks that they agree).
RUNTIME = [
    "torch==2.13.0",
    "numpy==2.4.6",
    "threadpoolctl==3.8.0",
    "onnxruntime==1.30.0",
    "ros-jazzy-rclpy==7.1.6",
    "ros-jazzy-common-interfaces==5.3.6",
    "ros-jazzy-rmw-fastrtps-cpp==8.4.3",
    "ray==2.61.0",
    "PyYAML==6.0.4",
    "tqdm==4.70.1",
    "psutil==7.2.2",
    "matplotlib==3.11.2",
    "imageio==2.38.2",
    "imageio-ffmpeg==0.6.0",
    "mcap==1.6.0",
    "mcap-ros2-support==0.6.0",
]
TEST = ["pytest==9.2.0", "pytest-timeout==2.4.0", "rosbags==0.11.9", "hypothesis==6.173.2", "onnx==1.23.1"]

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(
        include=["dhc_ros", "dhc_ros.*", "sim_world", "sim_world.*", "dhc_msgs_py", "dhc_msgs_py.*"]
    ),
    # As an ament_python package lays out share/: the index marker, package.xml, the parameter files,
    # the shipped model (dhc_ros.policy.checkpoint.default_checkpoint finds it there) and the quickstart set.
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml"))),
        (f"share/{PACKAGE}/models", ["models/dhc_default.pt", "models/dhc_default.npz", "models/dhc_default.md"]),
        (f"share/{PACKAGE}/data", sorted(glob("data/*.npz"))),
    ],
    install_requires=["setuptools", *RUNTIME],
    extras_require={"test": TEST},
    zip_safe=True,
    maintainer="dhc_ros developers",
    maintainer_email="dhc-ros@example.com",
    description="DHC multi-agent path finding executed decentralised on ROS 2",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "dhc-eval = dhc_ros.tools.eval:main",
            "dhc-export = dhc_ros.tools.export:main",
            "dhc-world = sim_world.node.world_node:main",
            "dhc-agent = dhc_ros.agent.node:main",
            "dhc-launch = dhc_ros.tools.launch:main",
            "dhc-echo = dhc_ros.tools.echo:main",
            "dhc-swap-checkpoint = dhc_ros.tools.swap_checkpoint:main",
            "dhc-train = dhc_ros.training.dqn.cli:main",
            "dhc-imitate = dhc_ros.training.imitation.cli:main",
            "dhc-plot-training = dhc_ros.training.plot:main",
            "dhc-record = dhc_ros.tools.record:main",
            "dhc-render = dhc_ros.tools.render:main",
            "dhc-failures = dhc_ros.tools.failures:main",
            "dhc-make-instances = dhc_ros.tools.make_instances:main",
        ],
    },
)
