"""The Zenoh configuration of author and rig: peer mode, explicit endpoints, the size limit of a rig's session,
authentication, and the command-line options that set them."""

from __future__ import annotations

import argparse
import json
import re
from collections.abc import Sequence
from pathlib import Path

import zenoh

from physics.errors import UserError

from .keys import DEFAULT_PREFIX

DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
MAX_RIG_MESSAGE_BYTES = 1024 * 1024
"""Largest Zenoh message a rig's session delivers (above every `MAX_*_BYTES`, so an oversized payload up to it
still gets a reply naming its size); larger ones are dropped by Zenoh before any callback sees them."""

_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_KNOWN_PROTOCOLS = (*_IP_PROTOCOLS, "unixsock-stream", "unixpipe", "serial", "vsock")
_HOST_RE = re.compile(r"^(\[[0-9A-Fa-f:.%a-z]+\]|[A-Za-z0-9]([A-Za-z0-9.-]{0,251}[A-Za-z0-9])?)$")
_PATH_KEYS = (
    "transport/auth/usrpwd/dictionary_file",
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate",
)


def check_endpoint(endpoint: str, option: str = "--connect") -> str:
    """Check a Zenoh endpoint `PROTOCOL/HOST:PORT` (e.g. `tcp/192.168.1.20:7447`). Raises `UserError`."""
    example = f"{option} {endpoint!r}: not an endpoint like tcp/192.168.1.20:7447"
    proto, _, rest = endpoint.partition("/")
    if not rest or proto not in _KNOWN_PROTOCOLS:
        raise UserError(f"{example} (protocol {proto!r} is not one of {', '.join(_KNOWN_PROTOCOLS)})")
    if proto in _IP_PROTOCOLS:
        address = re.split(r"[?#]", rest, maxsplit=1)[0]
        host, sep, port = address.rpartition(":")
        lowest = 1 if option == "--connect" else 0
        if not sep or not port.isdigit() or not lowest <= int(port) <= 65535:
            raise UserError(f"{example} (port {port!r} is not {lowest}-65535)")
        if not _HOST_RE.match(host) or (re.fullmatch(r"[0-9.]+", host) and not _is_ipv4(host)):
            raise UserError(f"{example} (host {host!r} is not an IP address or host name)")
    return endpoint


def _is_ipv4(host: str) -> bool:
    parts = host.split(".")
    return len(parts) == 4 and all(p.isdigit() and int(p) <= 255 for p in parts)


def _zenoh_message(error: Exception) -> str:
    """Zenoh's error text as one line, without its Rust source location."""
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(error))
    msg = re.search(r'msg: "((?:[^"\\]|\\.)*)"', text)
    where = re.search(r"line: (\d+), column: (\d+)", text)
    if msg:
        return msg.group(1) + (f" (line {where.group(1)}, column {where.group(2)})" if where else "")
    pest = re.search(r"-->\s*(\d+):(\d+).*?=\s*(.+)", text, re.S)
    if pest:
        return f"{' '.join(pest.group(3).split())} (line {pest.group(1)}, column {pest.group(2)})"
    return " ".join(text.split())


def _get(config: zenoh.Config, key: str) -> object:
    return json.loads(config.get_json(key))


def zenoh_config(
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | Path | None = None,
    *,
    default_connect: Sequence[str] = (),
    default_listen: Sequence[str] = (),
    max_message_bytes: int | None = None,
    shared_memory: bool | None = None,
) -> zenoh.Config:
    """A Zenoh configuration for shiftfeel: peer mode, multicast scouting off, explicit endpoints.

    **Arguments:**

    - `connect`, `listen`: endpoints from the command line; they replace the file's lists.
    - `config_file`: a Zenoh JSON5 file (user/password, TLS, access control: see `runtime/config/`).
      Relative paths of its password dictionary and certificates are taken relative to the file.
      The file may set `mode` (e.g. `client` to go through a router); multicast scouting is always off.
    - `default_connect`, `default_listen`: used when neither the command line nor the file gives endpoints.
      Without them a node listens nowhere (Zenoh's default would be every interface).
    - `max_message_bytes`: largest message the session delivers; larger ones are dropped on arrival
      (a rig: `MAX_RIG_MESSAGE_BYTES`). None keeps Zenoh's (or the file's) limit, 1 GiB by default.
    - `shared_memory`: False turns Zenoh's shared-memory transport off, whatever the file says (a rig: a peer on
      the same machine then sends over its link, and the rig maps none of the peer's segments, which
      eclipse-zenoh 1.10 keeps mapped after the peer has gone; docs/decisions.md). None keeps Zenoh's (or the
      file's) setting, on by default.

    Raises `UserError` (one line) for a missing or malformed file or endpoint.
    """
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise UserError(f"--zenoh-config {config_file}: no such file")
        try:
            config = zenoh.Config.from_file(str(path))
        except zenoh.ZError as e:
            raise UserError(f"--zenoh-config {config_file}: {_zenoh_message(e)}") from None
        for key in _PATH_KEYS:
            value = _get(config, key)
            if isinstance(value, str) and value and not Path(value).is_absolute():
                config.insert_json5(key, json.dumps(str((path.parent / value).resolve())))
    else:
        config = zenoh.Config()
    pristine = zenoh.Config()
    try:
        if _get(config, "mode") is None:
            config.insert_json5("mode", json.dumps("peer"))
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("timestamping/enabled", "true")  # the status cache (advanced publisher) needs it
        if shared_memory is not None:
            config.insert_json5("transport/shared_memory/enabled", json.dumps(bool(shared_memory)))
        if max_message_bytes is not None:
            # Zenoh's own bound on a reassembled message; it lets some through, so the filter below as well.
            config.insert_json5("transport/link/rx/max_message_size", str(int(max_message_bytes)))
            # and no larger payload on any key (e-stop included) reaches a callback of this session
            big = {
                "id": "shiftfeel-size-limit",
                "flows": ["ingress"],
                "messages": ["put", "delete", "query", "reply"],
                "key_exprs": ["**"],
                "size_limit": int(max_message_bytes),
            }
            filters = _get(config, "low_pass_filter")
            config.insert_json5("low_pass_filter", json.dumps([*(filters if isinstance(filters, list) else []), big]))
        for option, given, default, key in (
            ("--connect", connect, default_connect, "connect/endpoints"),
            ("--listen", listen, default_listen, "listen/endpoints"),
        ):
            for endpoint in given:
                check_endpoint(endpoint, option)
            current = _get(config, key)
            if given:
                config.insert_json5(key, json.dumps(list(given)))
            elif current == _get(pristine, key) or not current:
                config.insert_json5(key, json.dumps(list(default)))
    except zenoh.ZError as e:
        raise UserError(f"Zenoh configuration: {_zenoh_message(e)}") from None
    return config


def authentication_of(config: zenoh.Config) -> str | None:
    """How peers are authenticated by this configuration (`"user/password"`, `"TLS client certificates"`), or
    None when anyone who reaches the endpoints may open a session."""
    if _get(config, "transport/auth/usrpwd/dictionary_file"):
        return "user/password"
    if _get(config, "transport/link/tls/enable_mtls") is True:
        return "TLS client certificates"
    return None


def open_rig_warning(config: zenoh.Config) -> str | None:
    """What a rig without authentication says once at start (None when its configuration authenticates peers)."""
    if authentication_of(config) is not None:
        return None
    return (
        "this rig runs Zenoh without authentication: anyone who reaches its endpoints can push profiles to it, "
        "stop it, and answer in its name; use --zenoh-config with user/password or TLS and access control "
        "(runtime/config/, see the README)"
    )


def configured_endpoints(config: zenoh.Config) -> list[str]:
    """The connect endpoints of a configuration (for messages like "nothing answered at ...")."""
    value = _get(config, "connect/endpoints")
    return [str(v) for v in value] if isinstance(value, list) else []


def open_session(config: zenoh.Config) -> zenoh.Session:
    """Open a Zenoh session; a failure (port in use, bad certificate, ...) is a one-line `UserError`."""
    try:
        return zenoh.open(config)
    except zenoh.ZError as e:
        raise UserError(f"cannot open a Zenoh session: {_zenoh_message(e)}") from None


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """The Zenoh options shared by every command that talks to rigs (and by `shiftfeel rig`)."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"endpoint to connect to, e.g. tcp/192.168.1.20:{DEFAULT_PORT} (repeatable)",
    )
    group.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"endpoint to listen on, e.g. tcp/0.0.0.0:{DEFAULT_PORT} (repeatable)",
    )
    group.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="Zenoh JSON5 configuration (user/password, TLS, access control; see runtime/config/)",
    )
    group.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"key prefix of the rigs (default {DEFAULT_PREFIX})")


def config_from_args(args: argparse.Namespace, role: str) -> zenoh.Config:
    """The configuration from `add_zenoh_arguments` options; `role` `"author"` connects to
    `DEFAULT_ENDPOINT` by default, `"rig"` listens on it by default, with the size limit of a rig's session
    and without shared memory (both bound what client sessions can leave in a long-running rig)."""
    if role not in ("author", "rig"):
        raise ValueError(f"role must be 'author' or 'rig', got {role!r}")
    default = [DEFAULT_ENDPOINT]
    return zenoh_config(
        args.connect,
        args.listen,
        args.zenoh_config,
        default_connect=default if role == "author" else (),
        default_listen=default if role == "rig" else (),
        max_message_bytes=MAX_RIG_MESSAGE_BYTES if role == "rig" else None,
        shared_memory=False if role == "rig" else None,
    )
