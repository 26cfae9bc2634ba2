"""Install hand_bringup the ament way: executables land in lib/hand_bringup/ for `ros2 run`."""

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
        # the page `speech-hand view` serves, built from web/ (npm ci && npm run build)
        ("share/" + package_name + "/web", glob("web/*")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="speech-hand developers",
    maintainer_email="speech-hand@example.org",
    description="Shared parameter files, launch files and the speech-hand command line.",
    license="Apache-2.0",
    extras_require={"test": ["pytest"]},
    entry_points={
        "console_scripts": [
            'speech-hand = hand_bringup.cli:main',
        ],
    },
)
