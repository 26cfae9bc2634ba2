"""Install node_common the ament way (a library: no executables)."""

from setuptools import find_packages, setup

package_name = "node_common"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="speech-hand developers",
    maintainer_email="speech-hand@example.org",
    description="Validated parameters and guarded callbacks shared by the speech-hand nodes.",
    license="Apache-2.0",
    extras_require={"test": ["pytest"]},
)
