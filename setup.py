"""ament_python package that also installs with plain pip (no ROS needed)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "vio_backend"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
    ],
    python_requires=">=3.10",
    install_requires=[
        "gtsam>=4.3,<4.4",
        "numpy>=1.26",
        "opencv-python-headless>=4.8",
        "rosbags>=0.10",
        "evo>=1.28",
        "matplotlib>=3.6",
        "pyyaml>=6.0",
        "scipy>=1.10",
    ],
    extras_require={"test": ["pytest>=7.4"]},
    tests_require=["pytest"],
    zip_safe=True,
    maintainer="vio_backend maintainers",
    maintainer_email="maintainers@vio-backend.org",
    description="Visual-inertial odometry backend on GTSAM: iSAM2 and fixed-lag smoothing.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "vio-backend = vio_backend.cli:main",
            # ROS 2 executables (need rclpy; installed to lib/vio_backend for ros2 run)
            "vio_node = vio_backend.ros.node:main",
            "vio_bag_player = vio_backend.ros.bag_player:main",
        ],
    },
)
