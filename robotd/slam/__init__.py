"""gmapping-style Rao-Blackwellized particle filter SLAM (report §2.3.3)."""
