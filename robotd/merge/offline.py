"""``robotd merge A.yaml B.yaml [C.yaml ...]``: offline merging of map_server maps (§3.3).

Each YAML carries the extra key ``center: [x, y]`` (metres, that map's frame). ``--json``
prints one object: ``accepted``, ``rotations_deg`` (the angle bringing each map into the
first map's frame about the centres, counter-clockwise positive, keyed by file stem),
``scores``, ``method``, ``ms`` (merge compute time; file reading and the one-off loading
of the compiled kernels, ``load_ms``, excluded). ``--png`` writes the
merged map in the colours of Fig. 3.15.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("maps", nargs="+", type=Path, help="map_server YAML files (>= 2)")
    parser.add_argument("--method", choices=("similarity", "hough"), default=None,
                        help="rotation search (default: the config's merge.method)")  # fmt: skip
    parser.add_argument("--profile", choices=("robotd", "report"), default="robotd",
                        help="report: the report's method as printed (merge.profile)")  # fmt: skip
    parser.add_argument("--png", type=Path, help="write the merged map here")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--translation", type=float, default=None,
                        help="translation search half-width, metres (0 = off)")  # fmt: skip


def main(args: argparse.Namespace) -> int:
    from robotd.merge.config import MergeConfig
    from robotd.merge.mapfile import MapFileError, read_map
    from robotd.merge.params import params_from
    from robotd.merge.verify import merge, warm_up

    if len(args.maps) < 2:
        print("robotd merge: need at least two maps", file=sys.stderr)
        return 2
    try:
        maps = [read_map(p) for p in args.maps]
    except MapFileError as exc:
        print(f"robotd merge: {exc}", file=sys.stderr)
        return 1
    names = [m.name for m in maps]
    if len(set(names)) != len(names):
        print("robotd merge: map file stems must differ", file=sys.stderr)
        return 2
    cfg = MergeConfig(profile=args.profile)
    params = params_from(cfg, method=args.method, translation=args.translation)
    load_ms = warm_up(params)
    out = merge(maps, params)
    if args.png is not None:
        from robotd.merge.render import merged_png

        merged_png(maps, [0.0, *(out.rotations[m.name] for m in maps[1:])], args.png)
    if args.json:
        print(json.dumps({
            "accepted": out.accepted,
            "rotations_deg": {k: round(math.degrees(v), 3) for k, v in out.rotations.items()},
            "scores": out.scores,
            "method": params.method,
            "profile": args.profile,
            "order": out.order,
            "reason": out.reason,
            "ms": round(out.compute_ms, 3),
            "load_ms": round(load_ms, 1),
        }))  # fmt: skip
    else:
        verdict = "accepted" if out.accepted else f"rejected ({out.reason})"
        print(f"{verdict}; order {out.order}; {out.compute_ms:.1f} ms")
        for k, v in out.rotations.items():
            print(f"  {k}: {math.degrees(v):8.3f}°")
    return 0


if __name__ == "__main__":
    _parser = argparse.ArgumentParser(prog="robotd merge", description=__doc__)
    configure_parser(_parser)
    sys.exit(main(_parser.parse_args()))
