"""The experiment's datasets: what each is, where it comes from, and its ray graph.

simulated  Stage bitmaps "cave" and "hospital section" wandered by the simulator for two minutes;
noisy      the cave again with 5 % multiplicative range noise, and with pose noise (0.02 m, 0.5 deg);
paper      the paper authors' own Player/Stage recordings of the same worlds (data root
           `paper/`), at the paper's cell size 16/111 m, scored against the Stage bitmaps;
radish     Radish corrected logs with their poses held fixed, every HOLD_OUT-th scan left out of
           the map to score held-out scan prediction (they have no ground truth).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...core.scans import LaserScans
from ...eval.scan_prediction import split_hold_out
from ...graph.raygraph import RayGraph
from ...io.carmen.reader import read_carmen
from ...io.locate import data_root_or_default
from ...mapping.config import MappingConfig
from ...mapping.pipeline import build_graph
from ...model.sensor import SensorModel
from ...sim.simulator import LaserConfig, simulate
from ...sim.worlds import load_world, stage_world_path

log = logging.getLogger(__name__)

SIMULATED = {"cave": "cave", "hospital": "hospital_section"}     # dataset -> Stage bitmap
# The Stage cave again with the errors of real data: dataset -> (bitmap, what differs, simulate() kw)
NOISY = {"cave-noise5": ("cave", "multiplicative range noise 5 % (Stage's lasernoise)",
                         {"laser_noise_frac": 0.05}),
         "cave-noise2cm": ("cave", "additive range noise 0.02 m (a lidar's, below the cell)",
                           {"laser_noise_sigma": 0.02}),
         "cave-posenoise": ("cave", "pose noise 0.02 m, 0.5 deg (scans from the true poses)",
                            {"pose_noise": (0.02, 0.5)})}
BUILTIN_FALLBACK = {"cave": "cave", "hospital_section": "office"}  # Stage bitmap -> built-in world, when it is absent
# dataset -> (folder under paper/, log, Stage bitmap, world size in m of the paper's .world files)
PAPER = {"paper-cave": ("cave", "cave-paper.log.gz", "cave", (16.0, 16.0)),
         "paper-hospital": ("hospital_section", "hospital_section-paper.log.gz", "hospital_section", (45.25, 18.45))}
PAPER_RESOLUTION = 16.0 / 111.0  # the paper's maps: 111 cells across the 16 m cave
# The paper's own result images beside each recording: (method whose map ours stands beside, file)
PAPER_IMAGES = (("ground truth", "paper-gt-final.png"), ("ism", "paper-TwoAssumptionAlgo.png"),
                ("mh", "paper-SICKSlowMetropolis.png"), ("mh-heat", "paper-SICKDDMCMC.png"),
                ("bp-max", "paper-run_belief_propagation.png"), ("dd", "paper-dualdecomposition.png"))
RADISH_LOGS = {"freiburg": "freiburg-101-corrected", "intel": "intel-corrected", "aces": "aces-corrected",
               "csail": "csail-corrected"}
HOLD_OUT = 10  # Radish logs: every 10th scan is held out of the map and predicted from it
DATASETS = ("cave", "hospital", "cave-noise5", "cave-noise2cm", "cave-posenoise", "paper-cave", "paper-hospital",
            "intel", "aces", "csail", "freiburg")
QUICK_DATASETS = ("cave", "hospital", "freiburg")

SIM_SECONDS = 120.0
QUICK_SIM_SECONDS = 30.0


@dataclass
class Dataset:
    """A ray graph to map, with what the report and the figures need beside it."""

    name: str
    graph: RayGraph
    source: str
    n_scans: int
    n_measurements: int
    trajectory: np.ndarray                    # (T, 3) sensor poses
    truth: np.ndarray | None = None           # (ny, nx) bool ground truth (simulated and paper data)
    reference: np.ndarray | None = None       # Radish reference rendering, grey in [0, 1], row 0 at the bottom
    held: LaserScans | None = None            # held-out scans (Radish): scored by scan prediction
    scans: LaserScans | None = None           # the scans the graph was traced from (calibration reads them)
    paper_images: list = field(default_factory=list)  # [(method, RGB image in [0, 1], row 0 at the bottom)]
    resolution: float | None = None           # when the dataset fixes its own cell size (paper data)
    notes: list[str] = field(default_factory=list)


def shared_data_dir() -> Path:
    """The reference-data root (see slam_ogm.io.locate); ../shared/data when there is none."""
    return data_root_or_default()


def _dataset(name, scans: LaserScans, cell_size: float, source: str, **kw) -> Dataset:
    # traced as the paper's PCSM wants its rays (ending at their readings); a model fitted later that wants
    # them otherwise traces its own (main.py)
    graph = build_graph(scans, MappingConfig(resolution=cell_size, model=SensorModel(kind="pcsm")))
    world = kw.pop("world", None)
    truth = world.rasterise(graph.grid) if world is not None else None
    return Dataset(name=name, graph=graph, scans=scans, source=source, n_scans=scans.n_scans,
                   n_measurements=int(np.count_nonzero(scans.valid)), trajectory=scans.poses, truth=truth, **kw)


def simulated_dataset(name: str, *, seconds: float, resolution: float, seed: int) -> Dataset:
    """The Stage bitmap (or the built-in stand-in) wandered for `seconds`, traced at `resolution`;
    a NOISY dataset's errors added."""
    notes = []
    bitmap, errors, kw = NOISY.get(name, (SIMULATED.get(name), None, {}))
    kw = dict(kw)
    if "laser_noise_frac" in kw or "laser_noise_sigma" in kw:
        kw["laser"] = LaserConfig(noise_frac=kw.pop("laser_noise_frac", 0.0), noise_sigma=kw.pop("laser_noise_sigma", 0.0))
    stage = stage_world_path(bitmap)
    if stage is not None:
        world = load_world(stage)
        source = f"Stage bitmap {stage.name} ({world.size[0]:g} x {world.size[1]:g} m)"
    else:
        # Other data than the dataset names: said in the source, the report's notes and a warning (the tests
        # fail in CI without the bitmaps: tests/tools/test_experiment.py)
        world = load_world(BUILTIN_FALLBACK[bitmap])
        source = (f"built-in world {world.name!r} ({world.size[0]:g} x {world.size[1]:g} m) standing in for the "
                  f"Stage bitmap {bitmap}.png")
        notes.append(f"Stage bitmap {bitmap}.png not found under {shared_data_dir() / 'stage'}: "
                     f"used the built-in {world.name!r} world instead")
        log.warning("%s: %s", name, notes[-1])
    scans = simulate(world, seconds=seconds, seed=seed, progress=False, **kw)
    source += f", wander driver {seconds:g} s, seed {seed}" + (f", {errors}" if errors else "")
    return _dataset(name, scans, resolution, source, world=world, notes=notes)


def paper_dataset(name: str) -> Dataset | None:
    """The paper authors' recording of a Stage world at the paper's cell size; None when it is absent."""
    folder, log_name, bitmap, size = PAPER[name]
    path = shared_data_dir() / "paper" / folder / log_name
    stage = stage_world_path(bitmap)
    if not path.is_file() or stage is None:
        return None
    scans = read_carmen(path, progress=False).scans
    world = load_world(stage, size=size)
    images = []
    for method, image in PAPER_IMAGES:
        png = path.with_name(image)
        if png.is_file():
            images.append((method, load_reference_png(png, colour=True)))
    source = (f"the paper's recording {path.name} (poses in the bitmap frame), scored against {stage.name} "
              f"at {size[0]:g} x {size[1]:g} m")
    return _dataset(name, scans, PAPER_RESOLUTION, source, world=world, paper_images=images,
                    resolution=PAPER_RESOLUTION)


def radish_dataset(name: str, *, resolution: float) -> Dataset | None:
    """A Radish corrected log with its logged (laser) poses held fixed, every HOLD_OUT-th scan held out;
    None when the log is absent."""
    path = shared_data_dir() / "radish" / f"{RADISH_LOGS[name]}.log.gz"
    if not path.is_file():
        return None
    scans = read_carmen(path, laser_offset=0.0, progress=False).scans  # corrected poses are laser poses
    train, held = split_hold_out(scans, HOLD_OUT)
    png = path.with_name(f"{RADISH_LOGS[name]}.png")
    notes = []
    reference = load_reference_png(png) if png.is_file() else None
    if reference is None:
        notes.append(f"no reference rendering {png.name} beside the log")
    else:
        notes.append(f"reference {png.name} ({reference.shape[1]} x {reference.shape[0]} px) has no "
                     "resolution or origin: Fig. 4 shows it as-is, not aligned with our grid")
    source = (f"Radish {path.name}, logged corrected poses (laser offset 0); every {HOLD_OUT}th scan held out "
              f"({held.n_scans} of {scans.n_scans})")
    return _dataset(name, train, resolution, source, reference=reference, held=held, notes=notes)


def load_reference_png(path: Path, *, colour: bool = False) -> np.ndarray:
    """A reference image as levels in [0, 1] (grey, or RGB with `colour`), flipped so that row 0 is the bottom."""
    from PIL import Image

    with Image.open(path) as im:
        img = np.asarray(im.convert("RGB" if colour else "L"), dtype=np.float64) / 255.0
    return img[::-1]


def load_dataset(name: str, *, quick: bool, resolution: float, seed: int, notes: list[str]) -> Dataset | None:
    if name in SIMULATED or name in NOISY:
        return simulated_dataset(name, seconds=QUICK_SIM_SECONDS if quick else SIM_SECONDS,
                                 resolution=resolution, seed=seed)
    if name in PAPER:
        dataset = paper_dataset(name)
        if dataset is None:
            folder, log_name, bitmap, _ = PAPER[name]
            notes.append(f"{name}: skipped, paper/{folder}/{log_name} or stage/{bitmap}.png not found under "
                         f"{shared_data_dir()}")
        return dataset
    dataset = radish_dataset(name, resolution=resolution)
    if dataset is None:
        notes.append(f"{name}: skipped, {RADISH_LOGS[name]}.log.gz not found under {shared_data_dir() / 'radish'}")
    return dataset
