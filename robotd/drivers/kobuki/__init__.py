"""Yujin Kobuki: ``protocol`` (the pure codec), ``motion`` (odometry), ``client`` (the async
link), ``plugin`` (the bus shell) and ``stop`` (``robotd base stop``). Imports nothing itself."""
