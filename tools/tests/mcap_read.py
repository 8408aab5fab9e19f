"""Reads an MCAP file with the independent Python `mcap` reader (PyPI `mcap`, installed by scripts/setup)
and prints, as JSON, per topic: its schema name, schema encoding, message encoding and how many messages
were read; plus the statistics record's total and the metadata record names. Every message body is parsed
as JSON, so a message that is not valid JSON fails the read.

usage: python3 mcap_read.py FILE.mcap
"""
import json
import sys

from mcap.reader import make_reader


def main(path):
    topics = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages():
            t = topics.setdefault(
                channel.topic,
                {
                    "schema": schema.name if schema else None,
                    "schema_encoding": schema.encoding if schema else None,
                    "message_encoding": channel.message_encoding,
                    "count": 0,
                },
            )
            json.loads(message.data)
            t["count"] += 1
        metadata = [m.name for m in reader.iter_metadata()]
    stats = summary.statistics if summary else None
    print(json.dumps({
        "topics": topics,
        "statistics_message_count": stats.message_count if stats else None,
        "channel_count": len(summary.channels) if summary else None,
        "metadata": metadata,
    }))


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
