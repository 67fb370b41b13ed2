"""What tests in every folder share: where the repository is."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
"""The repository's root (configs/, deploy/, the package)."""
