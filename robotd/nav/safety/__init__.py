"""The safety layer: ``core`` (the velocity mux and the bumper latch, pure) and ``plugin``
(the ``safety`` plugin wiring them to the bus)."""
