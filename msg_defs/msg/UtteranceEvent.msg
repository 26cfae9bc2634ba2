# What traj_cnn heard and decided, once per detected utterance (or per continuous-mode
# window): the debug view of the node, on /traj_cnn/utterance.
# header.stamp is when the decision was made (just before any trajectory publish).
std_msgs/Header header
# Detected speech start and end (capture time of those samples).
builtin_interfaces/Time speech_start
builtin_interfaces/Time speech_end
float32 duration_s
# Mean and peak level of the speech frames, and the tracked noise floor, in dBFS.
float32 window_level_dbfs
float32 peak_level_dbfs
float32 noise_floor_dbfs
# Features + CNN forward, and last audio sample of the window -> publish, in ms.
float32 inference_ms
float32 latency_ms
# The model's output (clamped to [0, 1]) and what was published ([] = nothing).
float32[] output
float32[] published
# Nearest vocabulary trajectory to the output and its RMS distance.
string nearest_word
float32 nearest_distance
# "command" | "uncertain_relaxed" | "uncertain_ignored" | "speaker_rejected_relaxed" |
# "speaker_rejected_ignored" | "stale_dropped" (later than max_decision_age_s after the
# speech ended: nothing published)
string decision
# Speaker gate: cosine similarity to the enrolled profile (raw), and the AS-norm score
# against the shipped cohort (cohort standard deviations) that the threshold is compared
# with; both NaN when the gate is off; raw 0 and normalised -inf for audio with no voice.
float32 speaker_score
float32 speaker_score_normalised
