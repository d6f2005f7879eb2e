"""`slam-ogm convert`: a CARMEN log as a ROS bag, or the other way round (or another bag format)."""

from __future__ import annotations

from ...core.errors import UserError
from .common import read_recording_arg, write_recording


def execute(args) -> int:
    if args.output.resolve() == args.input.resolve():
        raise UserError(f"{args.output}: is the input; write the conversion elsewhere")
    rec = read_recording_arg(args, args.input)
    note = write_recording(args.output, rec.scans, rec.mount)
    scans = rec.scans
    print(f"wrote {args.output}: {scans.n_scans} scans of {scans.n_beams} beams, {scans.n_rays} readings"
          f"{', odometry' if scans.odometry is not None else ''}{', ground truth' if scans.truth is not None else ''}"
          f"{note}")
    return 0
