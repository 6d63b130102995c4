"""`tt topics`: every key of the bus with its message type, publishers and subscribers (from interfaces.graph),
fields and rate (also as JSON)."""

from __future__ import annotations

import argparse
import json

from interfaces import graph
from interfaces.keys import ALIVE, TOPICS


def describe() -> list[dict]:
    out = []
    for t in TOPICS:
        out.append({
            "key": t.key, "message": t.message.TYPE, "publishers": graph.publisher_names(t.key),
            "subscribers": graph.subscriber_names(t.key),
            "rate_hz": t.rate_hz, "description": t.description,
            "fields": [{"name": f.name, "kind": f.kind, "unit": f.unit, "frame": f.frame, "doc": f.doc}
                       for f in t.message.FIELDS],
        })
    out.append({"key": ALIVE, "message": None, "publishers": graph.publisher_names(ALIVE),
                "subscribers": graph.subscriber_names(ALIVE),
                "rate_hz": None, "description": "liveliness token of each running service", "fields": []})
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tt topics", description=__doc__)
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--fields", action="store_true", help="list every message field with unit and frame")
    args = parser.parse_args(argv)
    topics = describe()
    if args.json:
        print(json.dumps(topics, indent=2))
        return 0
    for t in topics:
        rate = f"{t['rate_hz']:g} Hz" if t["rate_hz"] else "event"
        print(f"{t['key']:32s} {t['message'] or '(token)':18s} {', '.join(t['publishers']):24s} -> "
              f"{', '.join(t['subscribers']):24s} {rate:8s} {t['description']}")
        if args.fields:
            for f in t["fields"]:
                unit = f" [{f['unit']}]" if f["unit"] else ""
                frame = f" in {f['frame']}" if f["frame"] else ""
                print(f"    {f['name']:18s} {f['kind']:6s}{unit}{frame}: {f['doc']}")
    return 0
