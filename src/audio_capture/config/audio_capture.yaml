# audio_capture_node's parameters with their defaults (test_config_file keeps this in step
# with the node). Use: speech-hand run audio_capture audio_capture_node --ros-args
#   --params-file $(prefix)/share/audio_capture/config/audio_capture.yaml
audio_capture:
  ros__parameters:
    source: mic                # mic (a PortAudio device) or file (WAV replay)
    device: ''                 # name (exact or unique substring) or index; '' = default
    input_rate: 0              # capture rate in Hz; 0 = the device's default
    channels: 1                # channels to open on the device
    channel_select: -1         # channel to publish; -1 = mix all down
    sample_format: int16       # device format: int16, int32 or float32
    block_ms: 20.0             # PortAudio block / file read block
    chunk_ms: 100.0            # length of each published AudioChunk
    output_rate: 16000         # published sample rate (the paper: 16 kHz)
    file: ''                   # WAV path, folder of WAVs, or comma-separated list
    realtime: true             # pace file replay by the wall clock
    loop: false                # replay the files forever
    wait_for_subscribers: 0    # file: wait for this many subscribers before replaying
    wait_for_node: ''          # file: also wait for this node's subscription ('' = any)
    queue_ms: 2000.0           # audio buffered between the callback and the publisher
    stall_timeout_s: 2.0       # no audio for this long = the device is gone
    on_device_error: retry     # missing/vanished device: retry, or exit with status 1
    retry_interval_s: 2.0      # between attempts to reopen a missing device
    diagnostics_period_s: 1.0  # period of the /diagnostics counters
    frame_id: microphone       # header.frame_id of the chunks
