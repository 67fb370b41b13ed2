"""What a robot keeps in ``state_dir`` across restarts (its centre, its merge, its map ...).

systemd restarts a daemon that crashed, froze or was killed; the operator should not have to
click the centre again, nor the fleet to find the merge again. Each plugin persists its own
piece under its own name here. Writes are atomic (a temporary file, fsync, rename), so a
daemon killed in the middle of a write leaves the previous version, never half a file. A
piece that is missing, unreadable or of another format version loads as None: the plugin
starts afresh and says so, and a bad file never keeps a robot from starting.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

FORMAT = 1
"""Version of the JSON envelope; a piece written by another version is ignored."""


class StateError(ValueError):
    """A persisted piece that exists but cannot be used (named in the message)."""


def write_atomic(path: Path, data: bytes, durable: bool = True) -> None:
    """Replace ``path`` by ``data`` all at once (owner-only), surviving a kill at any point.

    ``durable`` also syncs to disk, so the new version survives a power cut; a piece saved
    several times a second (it only has to outlive the process) passes False.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            if durable:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if not durable:
        return
    try:  # the rename itself is durable only once the directory is synced
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)


class StateStore:
    """Named pieces of persisted state under one directory (``<state_dir>/state``)."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory

    def path(self, name: str) -> Path:
        if not name or "/" in name or name.startswith("."):
            raise ValueError(f"bad state name {name!r}")
        return self.directory / name

    def save_json(self, name: str, value: dict[str, Any], durable: bool = True) -> None:
        """Persist a JSON-serialisable mapping as ``<name>.json``."""
        envelope = {"format": FORMAT, "value": value}
        data = json.dumps(envelope, allow_nan=False, separators=(",", ":")).encode()
        write_atomic(self.path(f"{name}.json"), data, durable)

    def load_json(self, name: str) -> dict[str, Any] | None:
        """The mapping saved under ``name``, None if there is none; StateError if unusable."""
        path = self.path(f"{name}.json")
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise StateError(f"{path}: cannot read: {exc}") from None
        try:
            envelope = json.loads(raw)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise StateError(f"{path}: not JSON: {exc}") from None
        if not isinstance(envelope, dict) or envelope.get("format") != FORMAT:
            raise StateError(f"{path}: not a format-{FORMAT} state file")
        value = envelope.get("value")
        if not isinstance(value, dict):
            raise StateError(f"{path}: no mapping inside")
        return value

    def save_bytes(self, name: str, data: bytes, durable: bool = True) -> None:
        write_atomic(self.path(name), data, durable)

    def load_bytes(self, name: str) -> bytes | None:
        try:
            return self.path(name).read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise StateError(f"{self.path(name)}: cannot read: {exc}") from None

    def remove(self, name: str) -> None:
        self.path(name).unlink(missing_ok=True)
