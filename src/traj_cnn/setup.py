"""Install traj_cnn the ament way: executables land in lib/traj_cnn/ for `ros2 run`."""

from setuptools import find_packages, setup

package_name = "traj_cnn"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    # The default vocabulary, model and speaker cohort ship inside the package, read with
    # importlib.resources.
    package_data={package_name: ["data/*.yaml", "data/*.pt", "data/*.md", "data/*.npz"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=False,  # default_model_path() hands torch.load a real file path
    maintainer="speech-hand developers",
    maintainer_email="speech-hand@example.org",
    description=(
        "Speech 2D features and the paper's CNN regressor: audio in, 5-finger trajectory out."
    ),
    license="Apache-2.0",
    extras_require={"test": ["pytest"]},
    entry_points={
        "console_scripts": [
            'traj_cnn_node = traj_cnn.traj_cnn_node:main',
        ],
    },
)
