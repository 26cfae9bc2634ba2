"""The taps give what the product's embedding computes on the way, and refuse bad layers."""

import numpy as np
import pytest
import torch
from layer_taps import LAST_CONV, layer_outputs, layers_from
from tone_corpus import tone_clip
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.speech_embedding import load_wheel_front_end


@pytest.fixture(scope="module")
def front_end():
    return load_wheel_front_end()


def _mel(front_end, clips: int) -> torch.Tensor:
    rng = np.random.default_rng(0)
    audio = np.concatenate([tone_clip(300.0, rng) for _ in range(clips)]).astype(np.float32)
    with torch.inference_mode():
        return front_end.mel(torch.from_numpy(audio[None]))


def test_the_last_tap_is_the_network_s_last_convolution(front_end):
    assert LAST_CONV == len(front_end.embedding.convs) - 1


def test_layer_outputs_end_in_the_embedding_and_refuse_bad_layers(front_end):
    mel = _mel(front_end, 3)
    with torch.inference_mode():
        early, last = layer_outputs(front_end.embedding, mel, [10, LAST_CONV])
        whole = front_end.embedding.sequence(mel)
    assert early.shape[:2] == (1, 72) and last.shape[1] == 96
    torch.testing.assert_close(last[:, :, :whole.shape[2], 0], whole, atol=0, rtol=0)
    for bad in ([], [LAST_CONV + 1], [-1], [5, 5]):
        with pytest.raises(TrajCnnError, match="distinct indices"):
            layer_outputs(front_end.embedding, mel, bad)


def test_layers_from_a_cached_layer_give_the_embedding_and_refuse_bad_starts(front_end):
    mel = _mel(front_end, 2)
    with torch.inference_mode():
        lower, last = layer_outputs(front_end.embedding, mel, [14, LAST_CONV])
        top = layers_from(front_end.embedding, lower, 15)
    torch.testing.assert_close(top, last, atol=0, rtol=0)
    for bad in (0, LAST_CONV + 1, -3):
        with pytest.raises(TrajCnnError, match="first must lie"):
            layers_from(front_end.embedding, lower, bad)
