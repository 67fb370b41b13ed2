"""Circular navigation about the scene centre, obstacle guards and bumper safety (§3.2.1-3.2.2)."""
