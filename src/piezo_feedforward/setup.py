"""ament_python package piezo_feedforward
(colcon installs console scripts to lib/piezo_feedforward, where ros2 run looks)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "piezo_feedforward"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/launch", glob("launch/*.py")),
        ("share/" + PACKAGE + "/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="Piezo nanopositioning maintainers",
    maintainer_email="maintainers@piezo-nanopositioning.org",
    description=open("package.xml").read().split("<description>")[1].split("</description>")[0],
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "reference_node = piezo_feedforward.reference_node:main",
        "feedforward_node = piezo_feedforward.feedforward_node:main",
    ]},
)
