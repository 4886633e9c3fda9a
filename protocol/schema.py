"""``python -m protocol.schema``: write the JSON Schema of every v1 message.

The file is committed; a test fails when it is stale. ``--check`` exits 1 if it would change.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from protocol import messages, topics
from protocol.version import FAMILIES, VERSION

SCHEMA_PATH = Path(__file__).parent / "schema" / "v1.json"


def build() -> dict[str, Any]:
    client = messages.CLIENT_ADAPTER.json_schema(ref_template="#/$defs/{model}")
    server = messages.SERVER_ADAPTER.json_schema(ref_template="#/$defs/{model}")
    defs: dict[str, Any] = {}
    defs.update(client.pop("$defs", {}))
    defs.update(server.pop("$defs", {}))
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"ramsd protocol {VERSION}",
        "description": (
            "Frames: 4-byte big-endian length + payload. First frame (client) is a JSON 'hello'; "
            "the server answers a JSON 'welcome' or 'error'. Later frames use the negotiated "
            "encoding (json or msgpack). Positions in metres, quaternions [x, y, z, w], "
            "right-handed frames, stamps in seconds."
        ),
        "version": VERSION,
        "families": {str(k): v for k, v in FAMILIES.items()},
        "topics": {
            name: {"qos": t.qos, "since": f"1.{t.since_minor}", "simulated_only": t.simulated_only}
            for name, t in topics.TOPICS.items()
        },
        "client_to_server": client,
        "server_to_client": server,
        "$defs": dict(sorted(defs.items())),
    }


def render() -> str:
    return json.dumps(build(), indent=2, sort_keys=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m protocol.schema", description=__doc__)
    p.add_argument("--check", action="store_true", help="exit 1 if the committed file is stale")
    args = p.parse_args(argv)
    text = render()
    if args.check:
        current = SCHEMA_PATH.read_text() if SCHEMA_PATH.exists() else ""
        if current != text:
            print(f"{SCHEMA_PATH} is stale: run python -m protocol.schema", file=sys.stderr)
            return 1
        return 0
    SCHEMA_PATH.parent.mkdir(parents=True, exist_ok=True)
    SCHEMA_PATH.write_text(text)
    print(f"wrote {SCHEMA_PATH}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
