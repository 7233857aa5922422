"""The learning service: phases 1-2 of LAP (teach, adapt) with a persisted skill store."""
