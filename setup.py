"""ament_python package definition: colcon builds it, ``ros2 run dmc_mapping <node>`` finds it."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE_NAME = "dmc_mapping"

setup(
    name=PACKAGE_NAME,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE_NAME}"]),
        (f"share/{PACKAGE_NAME}", ["package.xml"]),
        (f"share/{PACKAGE_NAME}/config", glob("config/*.yaml") + glob("config/*.xml")),  # params, Fast DDS profile
        (f"share/{PACKAGE_NAME}/launch", glob("launch/*.launch.py")),
    ],
    # rclpy and the ROS message packages come from the ROS distribution (package.xml) or,
    # in a plain virtual environment, from requirements.txt: never from install_requires.
    install_requires=["setuptools", "numpy", "pyyaml", "tqdm"],
    # evaluate cache --engine ray (docs/ray.md); ray[default] adds grpcio (ray:// client addresses)
    # and the dashboard a cluster wants; the pinned environment holds the bare ray the tests need
    # map_path as a postgresql:// URL: one map that a fleet shares (docs/fleet.md)
    extras_require={"ray": ["ray[default]==2.61.0"], "fleet": ["psycopg[binary]==3.3.6"]},
    zip_safe=True,
    maintainer="dmc_mapping developers",
    maintainer_email="dmc-mapping@example.org",
    description="Contextual visual mapping by distance, memorability and scene context.",
    license="BSD-3-Clause",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "scene_classifier_node = dmc_mapping.nodes.console_scripts:scene_classifier_node",
            "memorability_node = dmc_mapping.nodes.console_scripts:memorability_node",
            "dmc_mapper_node = dmc_mapping.nodes.console_scripts:dmc_mapper_node",
            "dmc_mapper_lifecycle_node = dmc_mapping.nodes.console_scripts:dmc_mapper_lifecycle_node",
            "localizer_node = dmc_mapping.nodes.console_scripts:localizer_node",
            "localizer_lifecycle_node = dmc_mapping.nodes.console_scripts:localizer_lifecycle_node",
            "dmc-mapping = dmc_mapping.cli:main",
        ],
    },
)
