"""The peer wire format (§3.2.3, made robust): authenticated, bounded, validated frames.

A frame on the TCP stream is::

    u32 big-endian N | payload (N - 32 bytes, msgpack) | HMAC-SHA256 tag (32 bytes)

and the payload is the envelope ``[version, type, sender, recipient, counter, body]``.

Why this shape:

* The length prefix is checked against :attr:`Limits.max_frame_bytes` before a single byte of
  the frame is buffered, and the tag is checked before the payload is parsed, so a sender
  without the fleet key can make us hash at most one bounded frame and nothing else.
* The tag covers the sender's and the recipient's names and a counter that must increase
  on each frame of a connection: a frame cannot be forged, replayed on the same connection,
  reflected back at its sender or replayed to another robot.
* Replays of whole recorded connections are stopped by a challenge: the listening side opens
  each connection with a fresh random nonce, and the dialler's hello must carry it. The
  hello also carries the dialler's per-boot session id, so a restart of a peer is seen as
  such (its counters start again under a new nonce; nothing needs to be remembered across
  connections).
* Grids travel zlib-compressed (a 400×400 map of 160 kB becomes ~8 kB at level 6, see
  bench/net.py), only when their version changed, and are decompressed into exactly
  ``width × height`` bytes after the dimensions were checked against
  :attr:`Limits.max_map_cells`; a compression bomb stops at that size.
* Before the hello authenticates a connection, frames may not exceed
  :data:`HANDSHAKE_FRAME_BYTES`: a client without the key makes us buffer 512 bytes.
* Every field is validated (types, finite floats, ranges, names, dtype and cell values)
  into the robot's own message types, and every position, resolution and map size against
  what is physically possible (:mod:`robotd.limits`, the config's ``limits``); anything else
  raises a :class:`WireError` subclass, whose ``reason`` names the counter the plugin
  increments.

A change of any body layout bumps :data:`PROTOCOL_VERSION`; frames of another version are
rejected with :class:`UnsupportedVersion` rather than misread.

Pure code: no sockets, no asyncio. The modules:

* :mod:`~robotd.net.wire.base`: constants, message types, errors, the fleet key, limits and
  the field validators every body uses;
* :mod:`~robotd.net.wire.peer_bodies` and :mod:`~robotd.net.wire.operator_bodies`: what
  travels between robots and between a robot and a station, with their wire forms;
* :mod:`~robotd.net.wire.framing`: sealing, splitting and opening frames;
* :mod:`~robotd.net.wire.sessions`: the two ends of a peer connection and of an operator
  connection, as state machines fed with bytes.
"""
