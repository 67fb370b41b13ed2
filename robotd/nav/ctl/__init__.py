"""The operator's control socket: ``cli`` (``robotd ctl``, the client; standard library
only), ``request`` (parsing a request line, pure) and ``plugin`` (the ``ctl`` plugin, the
server)."""
