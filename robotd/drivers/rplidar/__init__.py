"""Slamtec RPLidar: ``protocol`` (the pure codec), ``revolutions``, ``client`` (the async
link) and ``plugin`` (the bus shell)."""
