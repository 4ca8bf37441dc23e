"""ament_python package piezo_ident (colcon installs console scripts to lib/piezo_ident, where ros2 run looks)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "piezo_ident"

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
        "ident_node = piezo_ident.ident_node:main",
        "learning_node = piezo_ident.learning_node:main",
    ]},
)
