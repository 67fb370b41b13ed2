"""The mission: ``core`` (goal sequencing and detours, pure) and ``plugin`` (the ``planner``
plugin)."""
