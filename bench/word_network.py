"""The product's word network (EfficientWord-Net's ``resnet_50_arc``), found where pip put it.

Why: the word-network latency benchmark and the personalisation experiments time or probe
the network the default model ships with, read from the installed ``eff_word_net``
package instead of a checkpoint. A helper, not a benchmark: it has no main block.
"""

from __future__ import annotations

import importlib.util
import pathlib
import sys

from traj_cnn.runtime.word_gate import WORD_NETWORK_FILE
from traj_cnn.runtime.word_gate import WordNetwork as ProductWordNetwork

MODEL_FILE = WORD_NETWORK_FILE


class WordNetwork(ProductWordNetwork):
    """The product's word network (``traj_cnn.runtime.word_gate.WordNetwork``), found
    in the installed package's folder."""

    def __init__(self, package_dir: pathlib.Path, threads: int) -> None:
        super().__init__(package_dir / MODEL_FILE, threads)


def find_network() -> pathlib.Path | None:
    """The installed EfficientWord-Net package's folder, if its network file is there;
    None (with the reason on stderr) if not."""
    spec = importlib.util.find_spec("eff_word_net")
    if spec is None or spec.origin is None:
        print("the word network is not installed: pip install --no-deps "
              "EfficientWord-Net==1.0.5", file=sys.stderr)
        return None
    package_dir = pathlib.Path(spec.origin).parent
    if not (package_dir / MODEL_FILE).is_file():
        print(f"no {MODEL_FILE} in {package_dir}; reinstall EfficientWord-Net==1.0.5",
              file=sys.stderr)
        return None
    return package_dir
