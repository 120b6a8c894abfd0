"""One ament_python package, `dhc_ros`, holding the three Python packages of the stack.

The same tree installs with `pip install -e .` and builds with colcon on a ROS 2 Jazzy
install (setup.cfg puts the entry points where `ros2 run dhc_ros <tool>` finds them).
"""

from setuptools import find_packages, setup

PACKAGE = "dhc_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(
        include=["dhc_ros", "dhc_ros.*", "sim_world", "sim_world.*", "dhc_msgs_py", "dhc_msgs_py.*"]
    ),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
    ],
    install_requires=["setuptools", "numpy"],
    zip_safe=True,
    maintainer="dhc_ros developers",
    maintainer_email="dhc-ros@example.com",
    description="DHC multi-agent path finding executed decentralised on ROS 2",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "dhc-eval = dhc_ros.tools.eval:main",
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
