"""Voice commands: language packs, the Vosk command recogniser, audio in, the service."""
