"""The methods: name -> solver, its options dataclass, the options the variant fixes and what it is.

The CLI builds `--method` and the per-method flags from `METHODS`; the pipeline resolves a
`MappingConfig` into a solver call through `Method.options` and `Method.solve`. Whatever the rest of
the package needs to know about a method (does it minimise the forward model's energy, does it
compute a bound, can it start warm, can it update some rays alone) it asks its `Method`, never
its name.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from types import MappingProxyType
from typing import Callable, Mapping

from ..core.errors import UserError
from . import bp, dd, ism, mh, srmp
from .base import Callback, Options, Result, SolverState, Stop, require_bound_for_gap


@dataclass(frozen=True)
class Method:
    name: str
    solver: Callable[..., Result]           # the module's solve(graph, model, options, stop, ...)
    options_class: type[Options]
    summary: str
    fixed: Mapping[str, object] = field(default_factory=lambda: MappingProxyType({}))  # set by the variant
    # its labels minimise the forward model's energy: ties of unseen cells are the shadows' to settle
    # (`fill_shadows`), a beam model is worth calibrating for it, and its solve reads the rays' energies
    forward_model: bool = True
    # it takes `init_state`, the `Result.state` of an earlier run on this graph or a prefix of it
    warm_startable: bool = True
    # a warm start may update some rays alone, in the caller's arrays (`bp.BPState`'s active_rays and
    # undamped_rays): what an online update sweeps after a few scans moved
    local_updates: bool = False
    # one pass over the rays: no iterations to count or limit
    one_pass: bool = False
    # its labels are a Markov chain's samples, not a minimiser's (judged apart from the MAP solvers)
    sampler: bool = False
    # the options it defaults to under the beam model, given the options the user set: the beam model's
    # energies are log-likelihoods a few units apart, not PCSM's 1 / 900 / 1000
    beam_defaults: Callable[[Mapping], dict] = field(default=lambda options: {})
    # (graph, options, per-cell beliefs of a map of a sample of the scans, what it is) -> an init_state that starts
    # the solve from that map, where the solver would map a sample of its own first (None: it would not); the
    # model choice's winning map is one (mapping.selection)
    start_from_map: Callable[..., SolverState | None] | None = None

    @property
    def bounded(self) -> bool:
        """The solver computes a lower bound (so a gap tolerance applies): its options class says so."""
        return self.options_class.bounded

    def free_fields(self):
        """The option fields a user may set for this method (the variant's fixed ones excluded)."""
        return tuple(f for f in fields(self.options_class) if f.name not in self.fixed)

    def options(self, overrides: Mapping | Options | None = None, *, seed: int | None = None) -> Options:
        """The method's options: defaults, then `seed` where the solver takes one, then `overrides`.

        An override the method lacks, or one that contradicts the variant, is a UserError.
        """
        if isinstance(overrides, Options):
            if not isinstance(overrides, self.options_class):
                raise UserError(f"method {self.name} takes {self.options_class.__name__}, "
                                f"not {type(overrides).__name__}")
            values = overrides.to_dict()
        else:
            values = dict(overrides or {})
            names = {f.name for f in fields(self.options_class)}
            if seed is not None and "seed" in names:
                values.setdefault("seed", seed)
        for k, v in self.fixed.items():
            if k in values and values[k] != v:
                raise UserError(f"method {self.name} fixes option {k} = {v!r} (got {values[k]!r})")
        values.update(self.fixed)
        return self.options_class.from_dict(values, owner=self.name)

    def solve(self, graph, model, options: Mapping | Options | None = None, stop: Stop | None = None, *,
              callback: Callback = None, init_state: SolverState | None = None) -> Result:
        # checked here too, before the solver builds its state, so the error comes at once
        require_bound_for_gap(f"method {self.name}", self.options_class, stop)
        return self.solver(graph, model, self.options(options), stop, callback=callback, init_state=init_state)


def _bp_sum_beam_defaults(options: Mapping) -> dict:
    # from uniform messages sum-product cannot see the walls: it starts from a few max-product sweeps
    return {} if "warm_sweeps" in options else {"warm_sweeps": 5}


def _dd_beam_defaults(options: Mapping) -> dict:
    # DD's constant step of 50 suits PCSM's energies and overshoots the beam model's by orders of magnitude:
    # a Polyak step (scaled by the measured gap) converges instead, unless the user chose a step; and even
    # that needs tens of passes to come near BP-max's map, so DD starts from BP-max's labels
    defaults = {} if {"step", "alpha"} & set(options) else {"step": "polyak"}
    return defaults if "warm_start" in options else {**defaults, "warm_start": "bp-max"}


_ALL = (
    Method("ism", ism.solve, ism.ISMOptions, "log-odds inverse sensor model (the baseline)",
           forward_model=False, warm_startable=False, one_pass=True),
    Method("mh", mh.solve, mh.MHOptions, "Metropolis-Hastings (paper Sec. IV)", MappingProxyType({"heat_map": False}),
           sampler=True),
    Method("mh-heat", mh.solve, mh.MHOptions, "Metropolis-Hastings with the heat map (Sec. IV-A)",
           MappingProxyType({"heat_map": True}), sampler=True),
    Method("bp-sum", bp.solve, bp.BPOptions, "sum-product belief propagation (Sec. V-A)",
           MappingProxyType({"semiring": "sum", "start": "cold"}), local_updates=True,
           beam_defaults=_bp_sum_beam_defaults),
    Method("bp-max", bp.solve, bp.BPOptions, "max-product belief propagation (Sec. V-A)",
           MappingProxyType({"semiring": "max"}), local_updates=True, start_from_map=bp.start_from_map),
    Method("dd", dd.solve, dd.DDOptions, "subgradient dual decomposition (Sec. V-B)", beam_defaults=_dd_beam_defaults),
    Method("srmp", srmp.solve, srmp.SRMPOptions, "monotone block-coordinate ascent on the same dual"),
)
METHODS: Mapping[str, Method] = MappingProxyType({m.name: m for m in _ALL})


# What `slam-ogm map` runs without --method: with the beam model, BP-max's maps are as good as
# SRMP's at a fraction of SRMP's time per iteration, DD's lag behind, and BP-max stops on its own
# (the measurements: scripts/studies/model_constants/README.md).
DEFAULT_METHOD = "bp-max"


def available_methods() -> list[str]:
    """Every method name, in the order of the paper's comparison (baseline first)."""
    return list(METHODS)


def bounded_methods() -> list[str]:
    return [m.name for m in _ALL if m.bounded]


def get_method(name: str) -> Method:
    if name not in METHODS:
        raise UserError(f"unknown method {name!r}: choose one of {', '.join(METHODS)}")
    return METHODS[name]


def solve(method: str, graph, model, options: Mapping | Options | None = None, stop: Stop | None = None, *,
          callback: Callback = None, init_state: SolverState | None = None) -> Result:
    """Run `method` (a name of `METHODS`) with the shared signature."""
    return get_method(method).solve(graph, model, options, stop, callback=callback, init_state=init_state)
