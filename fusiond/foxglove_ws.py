"""A minimal Foxglove WebSocket client, for the tests and the benchmarks of the live view (never imported by the daemon).

It speaks the ``foxglove.sdk.v1`` subprotocol of the Foxglove SDK's server (formerly
``foxglove.websocket.v1``): it subscribes to every channel the server advertises and yields each
message-data frame with the channel it belongs to.  The SDK (0.30) sometimes answers a
subscription to a channel created a moment before with "unknown channel" (a race between its
advertise and its channel table), so every ``retry_s`` the client subscribes again to each
advertised channel that has sent nothing yet.

Needs ``websockets`` (a test dependency).

Example::

    for channel, log_time_ns, payload in messages(url, until=stop.is_set):
        print(channel["topic"], len(payload))
"""

from __future__ import annotations

import json
import struct
import time
from collections.abc import Callable, Iterator

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 0x01  # binary frame: op (1), subscription id (u32 LE), log time (u64 LE, ns), payload


def decoder(channel: dict) -> Callable[[bytes], object]:
    """A function payload bytes -> message for an advertised ``channel``: a protobuf message built from the
    channel's FileDescriptorSet, or the parsed JSON."""
    if channel["encoding"] == "json":
        if channel.get("schema"):
            json.loads(channel["schema"])  # the advertised JSON schema parses
        return json.loads
    if channel["encoding"] != "protobuf":
        raise ValueError(f"{channel['topic']}: encoding {channel['encoding']!r}, neither json nor protobuf")
    import base64

    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"])).FromString


def messages(url: str, until: Callable[[], bool], recv_timeout_s: float = 0.2, retry_s: float = 2.0,
             open_timeout_s: float = 10.0) -> Iterator[tuple[dict, int, bytes]]:
    """Connect to the Foxglove server at ``url``, subscribe to every advertised channel and yield
    ``(channel, log_time_ns, payload)`` per message, until ``until()`` is true or the server closes.

    Parameters
    ----------
    url : str
        ``ws://HOST:PORT``.
    until : callable
        Checked before each receive (so at least every ``recv_timeout_s``): True ends the iteration.
    recv_timeout_s : float
        Longest wait for one frame, s.
    retry_s : float
        Period of the re-subscription to advertised channels that sent nothing yet, s.
    open_timeout_s : float
        Longest wait for the connection, s.

    Raises
    ------
    ConnectionError
        The server did not accept the ``foxglove.sdk.v1`` subprotocol.
    """
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    with connect(url, subprotocols=[SUBPROTOCOL], open_timeout=open_timeout_s) as ws:
        if ws.subprotocol != SUBPROTOCOL:
            raise ConnectionError(f"{url}: subprotocol {ws.subprotocol!r}, not {SUBPROTOCOL}")
        channels: dict[int, dict] = {}  # channel id -> advertised channel
        heard: set[int] = set()  # channel ids a message came from
        subs: dict[int, int] = {}  # subscription id -> channel id

        def subscribe(ids) -> None:
            batch = []
            for cid in ids:
                sid = len(subs) + 1
                subs[sid] = cid
                batch.append({"id": sid, "channelId": cid})
            if batch:
                ws.send(json.dumps({"op": "subscribe", "subscriptions": batch}))

        retry = time.monotonic() + retry_s
        while not until():
            if time.monotonic() > retry:
                retry = time.monotonic() + retry_s
                subscribe([cid for cid in channels if cid not in heard])
            try:
                frame = ws.recv(timeout=recv_timeout_s)
            except TimeoutError:
                continue
            except ConnectionClosed:  # the server stopped
                return
            if isinstance(frame, str):
                op = json.loads(frame)
                if op.get("op") == "advertise":
                    for ch in op["channels"]:
                        channels[ch["id"]] = ch
                    subscribe([ch["id"] for ch in op["channels"]])
                elif op.get("op") == "unadvertise":
                    for cid in op.get("channelIds", ()):
                        channels.pop(cid, None)
                continue
            if not frame or frame[0] != OP_MESSAGE_DATA:
                continue  # another binary op (time, service responses): not a message
            sid, log_time_ns = struct.unpack_from("<IQ", frame, 1)
            cid = subs.get(sid)
            ch = channels.get(cid) if cid is not None else None
            if ch is None:
                continue
            heard.add(cid)
            yield ch, log_time_ns, frame[13:]
