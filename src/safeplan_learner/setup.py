"""ament_python package safeplan_learner (colcon build, and pip install -e for the .venv)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "safeplan_learner"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "tests"]),
    package_data={PACKAGE: ["assets/*", "assets/**/*"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config/algos", glob("config/algos/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="safeplan maintainers",
    maintainer_email="maintainers@safeplan.dev",
    description="Learners of safeplan (PPO, TRPO, Lagrangian, CPO, buffer variants) and the safeplan command.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "safeplan = safeplan_learner.commands.cli:main",
        "policy_node = safeplan_learner.nodes.policy_node:main",
        "learner_node = safeplan_learner.nodes.learner_node:main",
        "graph_container = safeplan_learner.nodes.container:main",
    ]},
)
