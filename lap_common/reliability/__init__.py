"""Reliability: fuzzing, fault and load scenarios against a running stack (tests, bench)."""
