"""Serial device drivers: pure codecs (bytes to messages) and thin async clients."""
