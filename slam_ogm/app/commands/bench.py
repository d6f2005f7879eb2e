"""`slam-ogm bench`: speed and memory figures (slam_ogm.app.bench), printed as a table and written as JSON."""

from __future__ import annotations

import json

from ...core.errors import UserError
from ...io.atomic import ensure_dir
from ...io.jsonfile import write_json
from ..bench.core import run_bench
from ..bench.large import bench_large, format_large, merge_into
from ..bench.models import bench_model_cost, format_model_cost
from ..bench.online import ONLINE_LOGS, bench_online, format_online

TABLE_HEAD = ["| figure | value | target |", "|---|---|---|"]


def execute(args) -> int:
    ensure_dir(args.json.parent)  # fail before the benchmark, not after it
    if args.online_logs is not None and not args.online_only:
        raise UserError("--online-logs applies to --online-only (the full bench runs every online log)")
    if args.large:
        section = bench_large(repeats=args.repeats, cold_start=args.cold_start)
        print("\n".join(TABLE_HEAD + format_large(section)))
        merge_into(args.json, section)
        print(f"wrote 'large_log' into {args.json}")
        return 0
    if args.distributed:
        from ..bench.distributed import bench_distributed, format_distributed  # loads dask: only when asked

        section = bench_distributed(quick=args.quick)
        print("\n".join(TABLE_HEAD + format_distributed(section)))
        merge_into(args.json, section, key="distributed")
        print(f"wrote 'distributed' into {args.json}")
        return 0
    if args.model_cost:
        section = bench_model_cost(repeats=min(args.repeats, 3) if args.quick else args.repeats)
        print("\n".join(TABLE_HEAD + format_model_cost(section)))
        merge_into(args.json, section, key="model_cost")
        print(f"wrote 'model_cost' into {args.json}")
        return 0
    if args.online_only:
        return _online_only(args)
    figures = run_bench(repeats=args.repeats, quick=args.quick, solvers=args.solvers, budget=args.budget,
                        poses=args.poses, bags=args.bags, online=args.online, online_method=args.online_method)
    write_json(args.json, figures)
    print(f"wrote {args.json}")
    return 0


def _online_only(args) -> int:
    online = bench_online(quick=args.quick, method=args.online_method, budget=args.budget,
                          logs=args.online_logs or ONLINE_LOGS)
    print("\n".join(TABLE_HEAD + format_online(online)))
    try:  # the logs not run this time keep their figures, as the file's other sections do
        kept = json.loads(args.json.read_text()).get("online", {})
    except (OSError, ValueError):
        kept = {}
    merge_into(args.json, {**kept, **online} if args.online_logs else online, key="online")
    print(f"wrote {args.json}")
    return 0
