"""The production executor: phase 3 of LAP (feed-forward runs at optimised speed)."""
