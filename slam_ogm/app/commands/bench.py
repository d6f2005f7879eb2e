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
DISTRIBUTED_OPTIONS = ("log", "resolution", "workers", "sweeps", "one_process")  # bench --distributed-NAME


def execute(args) -> int:
    ensure_dir(args.json.parent)  # fail before the benchmark, not after it
    if args.online_logs is not None and not args.online_only:
        raise UserError("--online-logs applies to --online-only (the full bench runs every online log)")
    distributed = _distributed_options(args)  # checked before any section runs
    if args.large:
        section = bench_large(repeats=args.repeats, cold_start=args.cold_start)
        print("\n".join(TABLE_HEAD + format_large(section)))
        merge_into(args.json, section)
        print(f"wrote 'large_log' into {args.json}")
        return 0
    if args.distributed:
        from ..bench.distributed import bench_distributed, format_distributed  # loads dask: only when asked

        section = bench_distributed(**distributed)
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


def _distributed_options(args) -> dict:
    """bench_distributed's keywords: --quick and the --distributed-* options given (the others keep its defaults)."""
    given = {name: getattr(args, f"distributed_{name}") for name in DISTRIBUTED_OPTIONS
             if getattr(args, f"distributed_{name}") is not None}
    if given and not args.distributed:
        raise UserError(f"--distributed-{next(iter(given)).replace('_', '-')} applies to --distributed")
    if "log" in given and not given["log"].is_file():
        raise UserError(f"--distributed-log {given['log']}: no such file")
    return {"quick": args.quick, **given}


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
