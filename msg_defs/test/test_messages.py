"""The generated hand_msgs types carry what the graph relies on."""

import numpy as np
from hand_msgs.msg import AudioChunk, FingerControllerState, UtteranceEvent


def test_audio_chunk_fields_and_int16_samples():
    fields = AudioChunk.get_fields_and_field_types()
    assert fields == {"header": "std_msgs/Header", "seq": "uint32", "sample_rate": "uint32",
                      "channels": "uint8", "samples": "sequence<int16>"}
    msg = AudioChunk(seq=7, sample_rate=16000, channels=1)
    msg.samples = np.array([-32768, 0, 32767], dtype=np.int16)
    assert list(msg.samples) == [-32768, 0, 32767]


def test_debug_and_controller_state_messages_exist_with_their_fields():
    assert {"speech_start", "speech_end", "latency_ms", "nearest_word", "decision",
            "speaker_score", "speaker_score_normalised"} <= set(
                UtteranceEvent.get_fields_and_field_types())
    assert {"setpoint", "measurement", "error", "output", "safe_state"} <= set(
        FingerControllerState.get_fields_and_field_types())
