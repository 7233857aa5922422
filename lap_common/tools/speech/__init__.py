"""Speech tools: test audio synthesis (espeak-ng) and corpora."""
