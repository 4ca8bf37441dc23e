"""ament_python package piezo_bringup (colcon installs console scripts to lib/piezo_bringup, where ros2 run looks)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "piezo_bringup"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/launch", glob("launch/*.py")),
        ("share/" + PACKAGE + "/config", glob("config/*.yaml") + glob("config/*.xml")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="Piezo nanopositioning maintainers",
    maintainer_email="maintainers@piezo-nanopositioning.org",
    description=open("package.xml").read().split("<description>")[1].split("</description>")[0],
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "monitor_node = piezo_bringup.monitor_node:main",
        "recorder_node = piezo_bringup.recorder_node:main",
        "launch_graph = piezo_bringup.launcher:main",
        "piezo_replay = piezo_bringup.replay:main",
        "piezo_ctl = piezo_bringup.ctl:main",
    ]},
)
