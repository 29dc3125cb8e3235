"""ament_python package safeplan_shield (colcon build, and pip install -e for the .venv)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "safeplan_shield"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "tests"]),
    package_data={PACKAGE: ["assets/*", "assets/**/*"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/shield*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="safeplan maintainers",
    maintainer_email="maintainers@safeplan.dev",
    description="Safety shield of unsupervised action planning: clustered recovery buffer and action filter (Hsu, Huang, Ha).",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "shield_node = safeplan_shield.nodes.shield_node:main",
        "cmd_vel_shield = safeplan_shield.nodes.cmd_vel_node:main",
    ]},
)
