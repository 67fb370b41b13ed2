"""The centre broadcaster: ``core`` (the frame tree and the depart rule, pure) and ``plugin``
(the ``center`` plugin)."""
