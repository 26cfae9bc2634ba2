"""Install hand_bringup the ament way: config, launch and URDF land in share/hand_bringup/."""

from glob import glob

from setuptools import find_packages, setup

package_name = "hand_bringup"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
        ("share/" + package_name + "/urdf", glob("urdf/*.urdf")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="speech-hand developers",
    maintainer_email="speech-hand@example.org",
    description="The hand's parameter files, launch, URDF and the demo.",
    license="Apache-2.0",
    extras_require={"test": ["pytest"]},
)
