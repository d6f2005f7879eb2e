"""Which methods run across workers, and why the others do not (one line each, shown by `map --help`)."""

from __future__ import annotations

from ..core.errors import UserError

DISTRIBUTED_METHODS = ("ism", "bp-max", "bp-sum", "dd")
NOT_DISTRIBUTED = {
    "srmp": "its sweeps are sequential by design (each ray update reads the ones before it)",
    "mh": "a Markov chain flips one cell at a time from the whole energy",
    "mh-heat": "a Markov chain flips one cell at a time from the whole energy",
}


def check_distributable(method: str, options=None) -> None:
    """A UserError unless `method` (with its options dataclass `options`) runs across workers."""
    if method in NOT_DISTRIBUTED:
        raise UserError(f"--workers: method {method} does not run across workers: {NOT_DISTRIBUTED[method]}")
    # the residual schedule's choice is each ray's own (its messages' moves, its cells' flips): each tile makes it
    if getattr(options, "schedule", "flood") == "random":
        raise UserError("--workers: BP's random schedule updates one factor after another from the whole "
                        "beliefs; across workers BP floods (--schedule flood or residual)")
