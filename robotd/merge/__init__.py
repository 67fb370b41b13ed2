"""Map merging about the shared scene centre (§3.3)."""
