"""A Foxglove WebSocket client of its own (subprotocol ``foxglove.websocket.v1``: the
server's ``advertise``, our ``subscribe``, binary message data), on the ``websockets``
library only: it imports nothing of excavator_control, so the tests see the live view as
the Foxglove app does.
"""
from __future__ import annotations

import json
import struct
import time
from typing import Any

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

#: the protocol's name: foxglove.websocket.v1, or foxglove.sdk.v1 as foxglove-sdk's server
#: (0.30) calls the same messages; the client offers both, the server picks
SUBPROTOCOLS = ('foxglove.websocket.v1', 'foxglove.sdk.v1')
OP_MESSAGE_DATA = 0x01
OP_TIME = 0x02


class FoxgloveClient:
    """Connects to ``url``; :meth:`collect` subscribes to topics and gathers their messages."""

    def __init__(self, url: str, timeout: float = 20.0, decode: bool = True) -> None:
        self.decode = decode            # False: keep the payloads as bytes (count, not read)
        t_end = time.monotonic() + timeout
        while True:
            try:
                self.ws = connect(url, subprotocols=list(SUBPROTOCOLS), open_timeout=5.0,
                                  max_size=None).__enter__()
                break
            except OSError:
                if time.monotonic() > t_end:
                    raise
                time.sleep(0.1)
        self.subprotocol = self.ws.subprotocol
        self.server_info: dict[str, Any] = {}
        self.channels: dict[int, dict[str, Any]] = {}       # id -> advertisement
        self.subs: dict[int, str] = {}                      # subscription id -> topic
        self.messages: dict[str, list[tuple[int, Any]]] = {}   # topic -> [(log_time, msg)]
        self.times: list[int] = []
        self.closed = False                  # the server closed the connection

    def topics(self) -> dict[str, dict[str, Any]]:
        return {c['topic']: c for c in self.channels.values()}

    def _handle(self, frame: Any) -> None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            op = msg.get('op')
            if op == 'serverInfo':
                self.server_info = msg
            elif op == 'advertise':
                for c in msg['channels']:
                    self.channels[int(c['id'])] = c
            elif op == 'unadvertise':
                for cid in msg['channelIds']:
                    self.channels.pop(int(cid), None)
            return
        if frame[0] == OP_MESSAGE_DATA:
            sub_id, log_time = struct.unpack_from('<IQ', frame, 1)
            topic = self.subs.get(sub_id)
            if topic is not None:
                payload = bytes(frame[13:])
                enc = self.topics()[topic]['encoding'] if self.decode else ''
                data = json.loads(payload) if enc == 'json' else payload
                self.messages.setdefault(topic, []).append((log_time, data))
        elif frame[0] == OP_TIME:
            self.times.append(struct.unpack_from('<Q', frame, 1)[0])

    def pump(self, seconds: float) -> None:
        t_end = time.monotonic() + seconds
        while True:
            left = t_end - time.monotonic()
            if left <= 0:
                return
            if self.closed:
                return
            try:
                self._handle(self.ws.recv(timeout=left))
            except TimeoutError:
                return
            except ConnectionClosed:
                self.closed = True
                return

    def wait_advertised(self, topics: list[str], timeout: float = 30.0) -> None:
        t_end = time.monotonic() + timeout
        while not set(topics) <= set(self.topics()):
            if time.monotonic() > t_end or self.closed:
                raise TimeoutError(f'not advertised: {sorted(set(topics) - set(self.topics()))}'
                                   f' (have {sorted(self.topics())})')
            self.pump(0.1)

    def subscribe(self, topics: list[str]) -> None:
        chans = self.topics()
        subs = []
        for topic in topics:
            sid = len(self.subs) + 1
            self.subs[sid] = topic
            subs.append({'id': sid, 'channelId': int(chans[topic]['id'])})
        self.ws.send(json.dumps({'op': 'subscribe', 'subscriptions': subs}))

    def wait_messages(self, topic: str, n: int = 1, timeout: float = 30.0) -> list:
        t_end = time.monotonic() + timeout
        while len(self.messages.get(topic, [])) < n:
            if time.monotonic() > t_end or self.closed:
                raise TimeoutError(f'{topic}: {len(self.messages.get(topic, []))} of {n} '
                                   'messages')
            self.pump(0.1)
        return self.messages[topic]

    def close(self) -> None:
        self.ws.close()
