"""LAP services, one package each (``python -m services.<name>``), on the bus layer.

The registry that ``lap up`` starts is :data:`lap_common.bus.registry.SERVICES`.
"""
