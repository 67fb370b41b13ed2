"""Peer exchange between robots: authenticated msgpack frames over TCP (§3.2.3)."""
