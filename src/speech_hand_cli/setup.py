"""Install speech_hand_cli the ament way: `speech-hand` lands in lib/speech_hand_cli/."""

from glob import glob

from setuptools import find_packages, setup

package_name = "speech_hand_cli"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        # the page `speech-hand view` serves, built from web/ (npm ci && npm run build)
        ("share/" + package_name + "/web", glob("web/*")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="speech-hand developers",
    maintainer_email="speech-hand@example.org",
    description="The speech-hand command line: the ros2cli stand-ins and the dispatcher.",
    license="Apache-2.0",
    extras_require={"test": ["pytest"]},
    entry_points={
        "console_scripts": [
            'speech-hand = speech_hand_cli.cli:main',
        ],
    },
)
