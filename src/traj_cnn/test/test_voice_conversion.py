"""Nearest-neighbour voice conversion of log-mel frames (personalisation augmentation)."""

import numpy as np
import pytest
from traj_cnn.errors import TrajCnnError
from traj_cnn.training.voice_conversion import convert, make_voice


def _mel(seed, frames=50, bands=32):
    return np.random.default_rng(seed).normal(size=(frames, bands)).astype(np.float32)


def test_a_clip_said_in_its_own_voice_with_one_neighbour_is_itself():
    mel = _mel(0)
    np.testing.assert_allclose(convert(mel, make_voice([mel]), 1), mel, atol=1e-5)


def test_a_louder_or_tilted_recording_of_the_same_voice_changes_nothing_but_the_level():
    """The match ignores each side's per-band mean (microphone, level), and the result
    keeps the take's level: a voice that is the take's frames + a per-band offset gives
    back the take's frames plus that offset's spectral shape, at the take's level."""
    mel = _mel(1)
    tilt = np.linspace(-2.0, 4.0, 32, dtype=np.float32)
    converted = convert(mel, make_voice([mel + tilt]), 1)
    np.testing.assert_allclose(converted, mel + tilt - tilt.mean(), atol=1e-4)
    assert converted.mean() == pytest.approx(mel.mean(), abs=1e-4)


def test_converted_frames_are_the_other_voices_own_frames():
    mel, other = _mel(2), _mel(3, frames=200)
    voice = make_voice([other[:120], other[120:]])  # two clips of one speaker
    converted = convert(mel, voice, 1) - (mel.mean() - other.mean())
    distances = np.abs(converted[:, None, :] - other[None]).max(axis=2)
    assert np.all(distances.min(axis=1) < 1e-4)  # every frame is one of the voice's
    averaged = convert(mel, voice, 4)
    assert averaged.shape == mel.shape and not np.allclose(averaged, converted)


@pytest.mark.parametrize("call, message", [
    (lambda: make_voice([]), "at least one clip"),
    (lambda: make_voice([np.zeros((0, 32))]), "with frames"),
    (lambda: convert(_mel(0, bands=16), make_voice([_mel(1)])), "bands"),
    (lambda: convert(_mel(0), make_voice([_mel(1, frames=3)]), 4), "neighbours"),
    (lambda: convert(_mel(0), make_voice([_mel(1)]), 0), "neighbours")])
def test_bad_voices_and_settings_are_refused(call, message):
    with pytest.raises(TrajCnnError, match=message):
        call()
