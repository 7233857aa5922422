"""The tools layer: the ``lap`` command line, benchmarks, the demo, the reliability
scenarios and the supervisor. The top layer: it may import everything below it."""
