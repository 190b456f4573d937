#!/usr/bin/env python3
"""Checks a Bi-LAT episode MCAP with readers that are not ours.

1. Python `mcap` + `mcap-ros2-support` decode EVERY message (via `mcap.reader.make_reader` and
   `mcap_ros2.decoder.DecoderFactory`); decoded values are checked for sanity (a misaligned CDR
   message decodes to garbage silently, so lengths, encodings and stamps are compared).
2. With --expect-json INSPECT.json (the output of `bilat-edge inspect --json`): the message
   counts per topic equal what our own reader found.
3. Rerun (the `rerun` CLI shipped by rerun-sdk, matching the Rust `rerun` crate): the file
   converts to .rrd (`rerun mcap convert FILE -o OUT.rrd`), the .rrd verifies
   (`rerun rrd verify`), and `rerun rrd print` shows the JointState topics as plottable
   `Scalars` (`<topic>/position`, `/velocity`, `/effort`) and the cameras as `Image`, with one
   row per message.

Usage: check_mcap.py FILE.mcap [--expect-json INSPECT.json] [--allow-truncated] [--no-rerun]

Exit status: 0 all checks passed, 1 a check failed, 2 bad usage or unreadable input,
3 a required Python module or the `rerun` CLI is missing (install with
`pip install -r tests/python/requirements.txt`). The last line printed is
`check_mcap: N passed, M failed`.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shutil
import subprocess
import sys
import tempfile
from collections import Counter, defaultdict
from pathlib import Path

EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_MISSING_DEPENDENCY = 3
RERUN_VERSION = "0.36.3"

try:
    from mcap.reader import NonSeekingReader, make_reader
    from mcap_ros2.decoder import DecoderFactory
except ImportError as e:  # pragma: no cover - depends on the environment
    print(
        f"check_mcap: missing Python module ({e}); "
        "run: pip install -r tests/python/requirements.txt",
        file=sys.stderr,
    )
    sys.exit(EXIT_MISSING_DEPENDENCY)

JOINT_STATE = "sensor_msgs/msg/JointState"
IMAGE = "sensor_msgs/msg/Image"
STRING = "std_msgs/msg/String"
EPISODE_META = "bilat_msgs/msg/EpisodeMeta"


class Checks:
    """Counts passed and failed checks and prints each result."""

    def __init__(self) -> None:
        self.passed = 0
        self.failed = 0

    def check(self, ok: bool, what: str, detail: str = "") -> bool:
        if ok:
            self.passed += 1
            print(f"PASS  {what}")
        else:
            self.failed += 1
            print(f"FAIL  {what}{': ' + detail if detail else ''}")
        return ok

    def finish(self) -> int:
        print(f"check_mcap: {self.passed} passed, {self.failed} failed")
        return 0 if self.failed == 0 else EXIT_FAILED


def stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def sanity(schema_name: str, msg, log_time: int) -> str | None:
    """Returns what is wrong with a decoded message, or None."""
    if schema_name == JOINT_STATE:
        n = len(msg.name)
        lengths = (n, len(msg.position), len(msg.velocity), len(msg.effort))
        if n == 0 or len(set(lengths)) != 1:
            return f"name/position/velocity/effort lengths {lengths}"
        if stamp_ns(msg.header) != log_time:
            return f"header stamp {stamp_ns(msg.header)} != log time {log_time}"
        if not all(math.isfinite(v) for v in (*msg.position, *msg.velocity, *msg.effort)):
            return "non-finite joint values"
    elif schema_name == IMAGE:
        if msg.encoding != "rgb8":
            return f"encoding {msg.encoding!r}, expected 'rgb8'"
        if msg.step != 3 * msg.width or len(msg.data) != msg.step * msg.height:
            return (
                f"{msg.width}x{msg.height} step {msg.step} with {len(msg.data)} bytes"
            )
        if stamp_ns(msg.header) != log_time:
            return f"header stamp {stamp_ns(msg.header)} != log time {log_time}"
    elif schema_name == STRING:
        if not isinstance(msg.data, str):
            return f"data is {type(msg.data).__name__}, not str"
    elif schema_name == EPISODE_META:
        stages = (len(msg.stage_names), len(msg.stage_reached), len(msg.stage_time_s))
        if len(set(stages)) != 1:
            return f"stage_names/stage_reached/stage_time_s lengths {stages}"
        if not msg.schema_version:
            return "empty schema_version"
        try:
            spec = json.loads(msg.robot_spec_json)
        except ValueError as e:
            return f"robot_spec_json is not JSON: {e}"
        if not isinstance(spec, dict) or "arms" not in spec:
            return "robot_spec_json has no arms"
    return None


def read_mcap(path: Path, allow_truncated: bool, checks: Checks):
    """Decodes every message. Returns (counts per topic, schema name per topic)."""
    counts: Counter[str] = Counter()
    schema_of: dict[str, str] = {}
    failures: list[str] = []
    insane: list[str] = []
    factory = DecoderFactory()
    decoders = {}
    truncated = None
    with open(path, "rb") as f:
        if allow_truncated:
            # A crashed file has no summary: stream it and stop at the damaged tail.
            reader = NonSeekingReader(f, decoder_factories=[factory])
        else:
            reader = make_reader(f, decoder_factories=[factory])
            try:
                summary = reader.get_summary()
            except Exception as e:  # noqa: BLE001
                print(f"note: no readable summary: {type(e).__name__}: {e}")
                summary = None
            checks.check(
                summary is not None,
                "the file has a summary (it was finalised)",
                "no summary: a crashed file? use --allow-truncated",
            )
        try:
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                topic = channel.topic
                counts[topic] += 1
                schema_of[topic] = schema.name if schema else ""
                try:
                    decoder = decoders.get(channel.id)
                    if decoder is None:
                        decoder = factory.decoder_for(channel.message_encoding, schema)
                        if decoder is None:
                            raise ValueError(
                                f"no decoder for encoding {channel.message_encoding!r} "
                                f"with schema {schema.name if schema else None!r}"
                            )
                        decoders[channel.id] = decoder
                    decoded = decoder(message.data)
                except Exception as e:  # noqa: BLE001 - every failure is reported
                    failures.append(f"{topic} at {message.log_time} ns: {type(e).__name__}: {e}")
                    continue
                wrong = sanity(schema_of[topic], decoded, message.log_time)
                if wrong:
                    insane.append(f"{topic} at {message.log_time} ns: {wrong}")
        except Exception as e:  # noqa: BLE001
            if not allow_truncated:
                failures.append(f"reading stopped: {type(e).__name__}: {e}")
            else:
                truncated = f"{type(e).__name__}: {e}"
    total = sum(counts.values())
    if truncated:
        print(f"note: reading stopped early (truncated file): {truncated}")
    print(f"{'topic':<28} {'schema':<30} {'messages':>9}")
    for topic in sorted(counts):
        print(f"{topic:<28} {schema_of[topic]:<30} {counts[topic]:>9}")
    checks.check(total > 0, "the file holds messages", "none found")
    checks.check(
        not failures,
        f"mcap_ros2 decodes every message ({total})",
        f"{len(failures)} failed, first: {failures[:3]}",
    )
    checks.check(
        not insane,
        "decoded messages are consistent (lengths, encodings, stamps = log time)",
        f"{len(insane)} inconsistent, first: {insane[:3]}",
    )
    return counts, schema_of


def compare_with_inspect(expect_json: Path, counts: Counter, checks: Checks) -> None:
    try:
        report = json.loads(expect_json.read_text())
    except (OSError, ValueError) as e:
        checks.check(False, f"read {expect_json}", str(e))
        return
    theirs = {c["topic"]: c["messages"] for c in report.get("channels", [])}
    ours = dict(counts)
    diff = {
        t: (ours.get(t), theirs.get(t))
        for t in set(ours) | set(theirs)
        if ours.get(t) != theirs.get(t)
    }
    checks.check(
        not diff,
        "per-topic counts equal bilat-edge inspect's",
        f"topic: (python, inspect) {diff}",
    )
    checks.check(
        report.get("messages") == sum(ours.values()),
        "total count equals bilat-edge inspect's",
        f"python {sum(ours.values())}, inspect {report.get('messages')}",
    )


def find_rerun() -> str | None:
    beside = Path(sys.executable).parent / "rerun"
    if beside.exists():
        return str(beside)
    return shutil.which("rerun")


def run(cmd: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600)


# `rerun rrd print` (0.36): "Chunk(<id>) with 216 rows (15.7 KiB) - /entity - data columns: [..]".
# Large counts may carry digit-group separators ("1 234", thin spaces): keep the digits only.
CHUNK_LINE = re.compile(r"with ([\d\s,\u2009\u202f]+) rows .*? - (\S+) - data columns: \[(.*)\]")


def check_rerun(path: Path, counts: Counter, schema_of: dict, allow_truncated: bool,
                checks: Checks) -> int | None:
    rerun = find_rerun()
    if rerun is None:
        print("check_mcap: the `rerun` CLI is missing (pip install rerun-sdk==" + RERUN_VERSION + ")",
              file=sys.stderr)
        return EXIT_MISSING_DEPENDENCY
    version = run([rerun, "--version"])
    checks.check(
        RERUN_VERSION in version.stdout,
        f"rerun CLI is {RERUN_VERSION} (matches the rerun crate)",
        version.stdout.strip() or version.stderr.strip(),
    )
    with tempfile.TemporaryDirectory(prefix="check_mcap-") as tmp:
        rrd = Path(tmp) / "episode.rrd"
        cmd = [rerun, "mcap", "convert", str(path), "-o", str(rrd)]
        if allow_truncated:
            cmd.append("--recover")
        conv = run(cmd)
        if not checks.check(
            conv.returncode == 0 and rrd.exists(),
            "rerun mcap convert produces an .rrd",
            f"exit {conv.returncode}: {conv.stderr.strip()[-2000:]}",
        ):
            return None
        verify = run([rerun, "rrd", "verify", str(rrd)])
        checks.check(
            verify.returncode == 0,
            "rerun rrd verify accepts the .rrd",
            f"exit {verify.returncode}: {(verify.stdout + verify.stderr).strip()[-2000:]}",
        )
        printed = run([rerun, "rrd", "print", str(rrd)])
        if not checks.check(printed.returncode == 0, "rerun rrd print reads the .rrd",
                            printed.stderr.strip()[-2000:]):
            return None
    rows: defaultdict[tuple[str, str], int] = defaultdict(int)
    for line in printed.stdout.splitlines():
        m = CHUNK_LINE.search(line)
        if m:
            n = int(re.sub(r"\D", "", m.group(1)))
            entity, columns = m.group(2), m.group(3).split()
            for column in columns:
                rows[(entity, column)] += n
    entities = sorted({e for e, _ in rows})
    print("rerun entities: " + ", ".join(entities))
    # What the Rerun loader must show per ROS type: entity suffixes and a component.
    expected = {
        JOINT_STATE: ([f"/{f}" for f in ("position", "velocity", "effort")], "Scalars:scalars"),
        IMAGE: ([""], "Image:buffer"),
        STRING: ([""], "TextDocument:text"),
    }
    names = {
        JOINT_STATE: "every JointState as position/velocity/effort scalars",
        IMAGE: "every camera as an Image",
        STRING: "the instruction as text",
    }
    for schema, (suffixes, component) in expected.items():
        topics = sorted(t for t, s in schema_of.items() if s == schema)
        if not topics:
            if schema != STRING:
                checks.check(False, f"Rerun shows {names[schema]}", f"no {schema} topic")
            continue
        wrong = []
        for topic in topics:
            for suffix in suffixes:
                n = rows.get((topic + suffix, component), 0)
                # A recovered (crashed) file may lose a little more in Rerun than in Python.
                ok = 0 < n <= counts[topic] if allow_truncated else n == counts[topic]
                if not ok:
                    wrong.append(f"{topic}{suffix} {component}: {n} rows for {counts[topic]} messages")
        per = "some rows per topic" if allow_truncated else "one row per message"
        checks.check(not wrong, f"Rerun shows {names[schema]}, {per}", "; ".join(wrong))
    return None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("mcap", type=Path, help="episode .mcap file")
    parser.add_argument("--expect-json", type=Path,
                        help="`bilat-edge inspect --json` output to compare counts with")
    parser.add_argument("--allow-truncated", action="store_true",
                        help="accept a crashed file without summary (reads up to the damage)")
    parser.add_argument("--no-rerun", action="store_true", help="skip the Rerun checks")
    args = parser.parse_args()
    if not args.mcap.is_file():
        print(f"check_mcap: {args.mcap} is not a file", file=sys.stderr)
        return EXIT_USAGE
    checks = Checks()
    print(f"checking {args.mcap}")
    counts, schema_of = read_mcap(args.mcap, args.allow_truncated, checks)
    if args.expect_json:
        compare_with_inspect(args.expect_json, counts, checks)
    if not args.no_rerun:
        status = check_rerun(args.mcap, counts, schema_of, args.allow_truncated, checks)
        if status is not None:
            checks.finish()
            return status
    return checks.finish()


if __name__ == "__main__":
    sys.exit(main())
