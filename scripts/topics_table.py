"""Print the key-expression table of shared/topics.py as Markdown (for README.md).

Usage: .venv/bin/python scripts/topics_table.py
"""

from __future__ import annotations

from shared import topics as t


def table() -> str:
    rows = ["| key | message | rate | kind | QoS |", "|---|---|---|---|---|"]
    for topic in t.ALL:
        msg = topic.msg.__name__ if topic.msg else "liveliness token"
        rate = f"{topic.rate_hz:g} Hz" if topic.rate_hz else "on event"
        qos = f"{'BLOCK' if topic.block else 'DROP'}, {topic.priority}{', express' if topic.express else ''}"
        if topic.kind in ("query", "liveliness"):
            qos = "-"
        rows.append(f"| `{topic.pattern()}` | {msg} | {rate} | {topic.kind} | {qos} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(table())
