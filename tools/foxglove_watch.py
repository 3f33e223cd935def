"""A Foxglove WebSocket client that subscribes to every channel and counts what arrives.

It stands in for Foxglove when measuring what a watched live view costs the graph
(docs/design.md, "Live view"): connect (retrying until the server is up), subscribe to every
advertised channel, and on the server's close or after ``--seconds`` print one JSON object
``{topic: messages received}`` on stdout.

    python tools/foxglove_watch.py ws://127.0.0.1:8765 --seconds 30
"""
from __future__ import annotations

import argparse
import json
import struct
import sys
import time

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("url", help="ws://host:port of the live view")
    p.add_argument("--seconds", type=float, default=60.0,
                   help="stop after this long (default 60 s; also stops when the server closes)")
    args = p.parse_args(argv)
    deadline = time.monotonic() + args.seconds
    while True:
        try:
            ws = connect(args.url, subprotocols=SUBPROTOCOLS, open_timeout=2.0)
            break
        except OSError:
            if time.monotonic() > deadline:
                print(f"foxglove_watch: no server at {args.url}", file=sys.stderr)
                return 1
            time.sleep(0.1)
    counts: dict[str, int] = {}
    topic_of: dict[int, str] = {}
    with ws:
        try:
            while time.monotonic() < deadline:
                try:
                    frame = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
                except TimeoutError:
                    break
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg.get("op") == "advertise":
                        subs = []
                        for ch in msg["channels"]:
                            sid = len(topic_of) + 1
                            topic_of[sid] = ch["topic"]
                            counts.setdefault(ch["topic"], 0)
                            subs.append({"id": sid, "channelId": ch["id"]})
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif frame[0] == 0x01:
                    (sid,) = struct.unpack_from("<I", frame, 1)
                    counts[topic_of[sid]] += 1
        except ConnectionClosed:
            pass
    print(json.dumps(counts, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
