#!/usr/bin/env python3
"""Reads a Bi-LAT dashboard .rrd with the Python rerun-sdk (must match the Rust `rerun` crate,
0.36.3) and prints a JSON summary: application ids, recording and blueprint stores, and per entity
the temporal and static row counts and the timelines.

Exit codes: 0 ok, 2 the file could not be read, 3 rerun-sdk is missing or the wrong version.
"""

import json
import sys

EXPECTED_VERSION = "0.36.3"


def main() -> int:
    if len(sys.argv) != 2:
        print("usage: check_rrd.py FILE.rrd", file=sys.stderr)
        return 2
    try:
        import rerun as rr
        from rerun.experimental import RrdReader
    except ImportError as e:  # pragma: no cover - environment
        print(f"rerun-sdk missing: {e}", file=sys.stderr)
        return 3
    version = getattr(rr, "__version__", "?")
    if version != EXPECTED_VERSION:
        print(f"rerun-sdk {version}, expected {EXPECTED_VERSION}", file=sys.stderr)
        return 3
    try:
        reader = RrdReader(sys.argv[1])
        recordings = reader.recordings()
        blueprints = reader.blueprints()
        entities: dict[str, dict] = {}
        timelines: set[str] = set()
        for chunk in reader.stream():
            path = chunk.entity_path.lstrip("/")
            e = entities.setdefault(path, {"rows": 0, "static_rows": 0, "timelines": set()})
            if chunk.is_static:
                e["static_rows"] += chunk.num_rows
            else:
                e["rows"] += chunk.num_rows
                for t in chunk.timeline_names:
                    e["timelines"].add(t)
                    timelines.add(t)
    except Exception as e:  # noqa: BLE001 - report any reader failure as a test failure
        print(f"cannot read {sys.argv[1]}: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    out = {
        "version": version,
        "applications": sorted({r.application_id for r in recordings}),
        "recordings": len(recordings),
        "blueprints": len(blueprints),
        "timelines": sorted(timelines),
        "entities": {
            k: {"rows": v["rows"], "static_rows": v["static_rows"], "timelines": sorted(v["timelines"])}
            for k, v in sorted(entities.items())
        },
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
