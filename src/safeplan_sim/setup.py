"""ament_python package safeplan_sim (colcon build, and pip install -e for the .venv)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "safeplan_sim"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "tests"]),
    package_data={PACKAGE: ["assets/*", "assets/**/*"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config/tasks", glob("config/tasks/*.yaml")),
        (f"share/{PACKAGE}/config/foxglove", glob("config/foxglove/*.json")),  # Foxglove layouts (README)
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="safeplan maintainers",
    maintainer_email="maintainers@safeplan.dev",
    description="MuJoCo safety tasks of safeplan with continuous cost and safety features.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "sim_node = safeplan_sim.sim_node:main",
        "recorder_node = safeplan_sim.recorder_node:main",
    ]},
)
