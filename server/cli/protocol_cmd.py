"""``cospace protocol schema``: the JSON Schema of every wire message, as one JSON document.

Prints ``{"version", "maxLine", "requests", "replies", "events", "controller_messages"}`` (see
:func:`cospace.protocol.schema.message_schemas`) on stdout; ``docs/protocol.md`` describes the
messages.
"""

from __future__ import annotations

import argparse
import json
import sys

from cospace.protocol.schema import message_schemas


def run_schema(args: argparse.Namespace) -> int:
    """Print the schema document; exit status 0."""
    indent = None if args.compact else 2
    sys.stdout.write(json.dumps(message_schemas(), indent=indent, sort_keys=False) + "\n")
    return 0


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``protocol`` subcommand (with ``schema``) to the ``cospace`` parser."""
    proto = subparsers.add_parser(
        "protocol",
        help="the middle-level interface on the wire",
        description="The middle-level interface (MLI) on the wire: JSON Lines messages.",
    )
    sub = proto.add_subparsers(dest="protocol_command", required=True, metavar="ACTION")
    schema = sub.add_parser(
        "schema",
        help="print the JSON Schema of every message as one JSON document",
        description=(
            "Print the JSON Schema of every message (requests, replies, events, controller "
            "messages) as one JSON document."
        ),
    )
    schema.add_argument("--compact", action="store_true", help="one line instead of indented")
    schema.set_defaults(func=run_schema)
