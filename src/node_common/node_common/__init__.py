"""Parameters and callback guards every speech-hand node uses the same way."""
