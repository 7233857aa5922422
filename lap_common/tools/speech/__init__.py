"""Speech tools: test audio synthesis (espeak-ng), corpora, and the microphone publisher."""
