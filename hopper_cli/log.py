"""``hopper log repair FILE [-o OUT]`` and ``hopper log info FILE``: MCAP log tools.

``repair`` copies every complete record of a truncated log (a SIGKILLed recorder) into a valid
indexed file; ``info`` prints the messages per key and the time span of a complete log.
"""

from __future__ import annotations

import argparse
import collections
from pathlib import Path

from shared.errors import ConfigError
from shared.mcap_io import read_log, repair


def build_parser(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True, parser_class=type(parser))
    rep = sub.add_parser("repair", help="make a truncated MCAP log valid and indexed again")
    rep.add_argument("file", metavar="FILE", help="the damaged .mcap file (left untouched)")
    rep.add_argument("-o", "--output", metavar="OUT", default=None,
                     help="repaired copy (default FILE with .repaired.mcap)")
    info = sub.add_parser("info", help="messages per key and time span of a log")
    info.add_argument("file", metavar="FILE")


MCAP_MAGIC = b"\x89MCAP0\r\n"


def _existing(path: str) -> Path:
    """``path`` as an existing file that starts like an MCAP log."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError("FILE", "no such file", path, source="cli")
    with p.open("rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise ConfigError("FILE", "is not an MCAP file (bad magic)", path, source="cli")
    return p


def _repair(args: argparse.Namespace) -> int:
    src = _existing(args.file)
    dst = Path(args.output) if args.output else src.with_name(f"{src.stem}.repaired.mcap")
    if dst.resolve() == src.resolve():
        raise ConfigError("--output", "must differ from FILE", str(dst), source="cli")
    if not dst.parent.is_dir():
        raise ConfigError("--output", "folder does not exist", str(dst), source="cli")
    count = repair(src, dst)
    print(f"recovered {count} messages: {dst}")
    return 0


def _info(args: argparse.Namespace) -> int:
    src = _existing(args.file)
    counts: collections.Counter[str] = collections.Counter()
    undecoded: collections.Counter[str] = collections.Counter()
    first = last = None
    for rec in read_log(src):
        counts[rec.key] += 1
        undecoded[rec.key] += rec.msg is None
        first = rec.log_time_ns if first is None else first
        last = rec.log_time_ns
    span = 0.0 if first is None or last is None else (last - first) * 1e-9
    print(f"{src}: {sum(counts.values())} messages on {len(counts)} keys over {span:.3f} s")
    width = max((len(k) for k in counts), default=3)
    for key, n in sorted(counts.items()):
        bad = f"  ({undecoded[key]} not decodable)" if undecoded[key] else ""
        print(f"  {key:<{width}}  {n:>8}{bad}")
    return 0


def run(args: argparse.Namespace) -> int:
    return _repair(args) if args.action == "repair" else _info(args)
