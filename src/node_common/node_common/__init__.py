"""Parameters, callback guards and the WAV reader every speech-hand node uses the same way."""
