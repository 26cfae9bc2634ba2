# Shared parameters of the whole speech-hand graph, in the standard ROS 2 form
# (node_name: ros__parameters: ...). Passed to every node with
# `--ros-args --params-file`, by `speech-hand launch` and by launch/speech_hand.launch.py.
audio_capture:
  ros__parameters:
    source: mic            # mic | file
    device: ""             # PortAudio device name or index; "" = the default device
    input_rate: 0          # 0 = the device's default rate
    channels: 1
    channel_select: -1     # -1 = mix all channels down
    chunk_ms: 100
    output_rate: 16000
    file: ""               # WAV file, folder or comma-separated list (source: file)
    realtime: true         # file source paced by the wall clock like a microphone
    loop: false
    on_device_error: retry # retry | exit

traj_cnn:
  ros__parameters:
    model_path: ""         # "" = the shipped default model
    mode: utterance        # utterance | continuous
    hop_ms: 100.0
    smoothing: median
    max_distance: 0.4      # safety rule, see traj_cnn/runtime/trajectory_decision.py
    on_uncertain: relax    # relax | ignore
    on_wrong_rate: resample
    early_commit_ms: 160.0 # a confident word is answered this long after it; 0 = off
    num_threads: 1

hand_driver:
  ros__parameters:
    backend: sim           # sim | i2c
    rate_hz: 100.0
    measurement_timeout_s: 0.2
    trajectory_timeout_s: 0.0   # 0 = hold the last command until the next one

hand_sim:
  ros__parameters:
    rate_hz: 200.0
    command_timeout_s: 0.2
    full_close_s: 0.8
    gain: 1.25
