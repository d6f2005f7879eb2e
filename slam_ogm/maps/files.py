"""Map files: ROS map_server PGM + YAML, a viewable PNG, and an NPZ with everything else.

Every file the project writes goes through `atomic_output` (or `AtomicFileSet` for a
group), so a crash or a failing writer never leaves a half-written file, nor a new
file beside the old versions of its siblings. The four files of one save carry one
generation id (a YAML comment, a PGM comment, a PNG text chunk, an NPZ field), and
`load_map` refuses a set whose files come from different saves (possible only if a
writer was SIGKILLed mid-commit, or files were copied by hand), naming the odd one out.

map_server conventions (http://wiki.ros.org/map_server):
  * grey value v in [0, 255] means p = (255 - v) / 255 of being occupied (v / 255 with negate: 1);
    p > occupied_thresh is occupied, p < free_thresh is free, anything else unknown;
  * image row 0 is the TOP of the map (highest y), whereas our grid row 0 is the lowest y;
  * `origin` is the world pose (x, y, yaw) of the lower-left pixel; the image path is
    relative to the YAML file.
Our writer uses 0 (occupied), 254 (free) and 205 (unknown), the values map_saver writes.

`save_map(..., values="probability")` writes the map in map_server's scale mode instead, as nav2's
map_saver does: in scale mode map_server reads a cell as unknown (-1) only from the image's alpha
channel (not opaque), else p = (255 - v) / 255 as 100 above occupied_thresh, 0 below free_thresh and
linearly in between (nav2: rint(100 (p - free) / (occ - free)); ROS 1: 1 + 98 of that ratio). PGM has no
alpha channel, so the YAML then names PREFIX.png: one RGBA pixel a cell, grey v = rint(255 (1 - P)),
unknown cells transparent, thresholds 0.001 / 0.999 so that map_server reads 0-100 % of P. PREFIX.pgm
stays the trinary map (labels) for whatever expects one. `load_map` reads both modes back as map_server
does (scale mode: P = clip((p - free) / (occ - free), 0, 1), occupied where P > 0.5, unknown where the
alpha is not 255); `load_map_probabilities` gives P itself.
"""

from __future__ import annotations

import json
import math
import os
import re
import secrets
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from ..core import limits
from ..core.errors import UserError
from ..core.grid import GridSpec
from ..eval.auc import label_probabilities
from ..io.atomic import AtomicFileSet
from ..io.flatyaml import NUMBER_RE, YamlEntry, dump_flat_yaml, parse_flat_yaml  # noqa: F401 (re-exported)
from ..io.inputs import read_input
from ..io.jsonfile import jsonable
from ..io.locks import locked
from ..solvers.base import TRACE_COLUMNS

OCCUPIED_GREY = 0
FREE_GREY = 254
UNKNOWN_GREY = 205
OCCUPIED_THRESH = 0.65
FREE_THRESH = 0.196
# scale mode (--values probability): map_server reads P in percent between these, 0 and 100 beyond
SCALE_OCCUPIED_THRESH = 0.999
SCALE_FREE_THRESH = 0.001
VALUES = ("trinary", "probability")
VALUES_KEY = "slam_ogm values"  # the YAML comment line saying what the image holds
MAP_SUFFIXES = (".pgm", ".yaml", ".png", ".npz")
NPZ_FORMAT_VERSION = 1
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# One id per save, in every file of the set: "<kind>" -> how it is written and found.
GENERATION_KEY = "slam_ogm generation"
_GENERATION_RE = re.compile(rb"^# slam_ogm generation:? ([0-9a-f]{8,64})[ \t\r]*$", re.MULTILINE)

# The PNG is for eyes: scale tiny grids up until the longer side has at least this many pixels.
_PNG_MIN_SIDE = 512
_PNG_MAX_SCALE = 16
_PNG_MAX_PIXELS = 1 << 28  # an explicit scale must not turn a big grid into gigabytes


def _field(entries: dict[str, YamlEntry], key: str, source: str, required: bool = True) -> YamlEntry | None:
    entry = entries.get(key)
    if entry is None and required:
        raise UserError(f"{source}: missing required field {key!r}")
    return entry


def _number(entries: dict[str, YamlEntry], key: str, source: str, default: float | None = None) -> float:
    entry = _field(entries, key, source, required=default is None)
    if entry is None:
        return float(default)
    if isinstance(entry.raw, list) or entry.quoted or not NUMBER_RE.match(entry.raw):
        raise UserError(f"{source}:{entry.line}: field {key!r} must be a number, got {entry.raw!r}")
    return float(entry.raw)


def _number_list(entries: dict[str, YamlEntry], key: str, source: str, length: int) -> list[float]:
    entry = _field(entries, key, source)
    items = entry.raw
    if not isinstance(items, list) or len(items) != length or not all(NUMBER_RE.match(s) for s in items):
        raise UserError(f"{source}:{entry.line}: field {key!r} must be a list of {length} numbers, got {items!r}")
    return [float(s) for s in items]


# --------------------------------------------------------------------------- PGM

def write_pgm(f: IO, image: np.ndarray, comment: str | None = None) -> None:
    """Binary (P5) 8-bit PGM; `image` is (H, W) uint8 with row 0 at the top."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    if image.ndim != 2:
        raise ValueError(f"PGM image must be 2-D, got shape {image.shape}")
    header = "P5\n"
    if comment:
        header += "".join(f"# {line}\n" for line in comment.splitlines())
    header += f"{image.shape[1]} {image.shape[0]}\n255\n"
    f.write(header.encode("ascii", errors="replace"))
    f.write(image.tobytes())


def _pgm_header(data: bytes, source: str) -> tuple[bytes, int, int, int, int]:
    """(magic, width, height, maxval, offset of the raster) of a P2/P5 file, comments skipped."""
    magic = data[:2]
    if magic not in (b"P5", b"P2"):
        raise UserError(f"{source}: not a PGM image (magic {magic!r}, expected P5 or P2)")
    pos = 2
    values = []
    names = ("width", "height", "maxval")
    while len(values) < 3:
        while pos < len(data) and (data[pos:pos + 1].isspace() or data[pos:pos + 1] == b"#"):
            if data[pos:pos + 1] == b"#":
                end = data.find(b"\n", pos)
                pos = len(data) if end < 0 else end + 1
            else:
                pos += 1
        start = pos
        while pos < len(data) and not data[pos:pos + 1].isspace() and data[pos:pos + 1] != b"#":
            pos += 1
        token = data[start:pos]
        if not token.isdigit():
            got = token.decode("latin-1") if token else "end of file"
            raise UserError(f"{source}: bad PGM header: {names[len(values)]} must be a positive integer, got {got!r}")
        values.append(int(token) if len(token) <= 12 else 10 ** 12)  # no 5000-digit int() (ValueError)
    width, height, maxval = values
    for side in (width, height):
        why = limits.IMAGE_SIDE.problem(side)
        if why is not None:
            raise UserError(f"{source}: bad PGM header: image side {why}")
    if not 0 < maxval <= 255:
        raise UserError(f"{source}: bad PGM header: maxval {maxval} is not supported (1..255, 8-bit only)")
    if pos >= len(data) or not data[pos:pos + 1].isspace():
        raise UserError(f"{source}: bad PGM header: no whitespace after maxval")
    return magic, width, height, maxval, pos + 1  # exactly one whitespace byte precedes a P5 raster


def read_pgm(path: str | os.PathLike) -> tuple[np.ndarray, int]:
    """((H, W) uint8 image, maxval) of a P5 or P2 PGM file."""
    path = Path(path)
    data = read_input(path)
    magic, width, height, maxval, offset = _pgm_header(data, str(path))
    n = width * height
    if magic == b"P5":
        raster = np.frombuffer(data, dtype=np.uint8, count=-1, offset=offset) if offset < len(data) else \
            np.zeros(0, np.uint8)
        if raster.size != n:
            raise UserError(f"{path}: PGM size mismatch: header says {width} x {height} = {n} pixels, "
                            f"file holds {raster.size} bytes of data")
    else:
        text = re.sub(rb"#[^\n]*", b" ", data[offset:]).split()
        if len(text) != n:
            raise UserError(f"{path}: PGM size mismatch: header says {width} x {height} = {n} pixels, "
                            f"file holds {len(text)} values")
        tokens = np.array(text, dtype=np.bytes_)
        digits = np.char.isdigit(tokens)
        if not digits.all():
            bad = tokens[np.flatnonzero(~digits)[0]].decode("latin-1")
            raise UserError(f"{path}: PGM data must be non-negative integers, got {bad!r}")
        raster = tokens.astype(np.int64)
    if int(raster.max(initial=0)) > maxval:
        raise UserError(f"{path}: PGM pixel value {int(raster.max())} exceeds maxval {maxval}")
    return raster.astype(np.uint8).reshape(height, width), maxval


def _read_image(path: Path, mode: str = "trinary") -> tuple[np.ndarray, int, np.ndarray | None]:
    """(grey image (row 0 at the top), its maxval, alpha (uint8, or None without an alpha channel)).

    PGM natively, PNG through Pillow as map_server allows. map_server averages the colour channels, and in
    trinary mode the alpha channel with them; in scale mode the alpha is apart (the unknown cells).
    """
    if _read_head(path, 8) != _PNG_MAGIC:
        image, maxval = read_pgm(path)
        return image, maxval, None
    from PIL import Image
    try:
        with Image.open(path) as im:
            has_alpha = im.mode in ("LA", "RGBA", "PA", "La", "RGBa") or "transparency" in im.info
            if has_alpha:
                arr = np.asarray(im.convert("RGBA"))
            else:
                arr = np.asarray(im.convert("RGB") if im.mode not in ("L", "RGB") else im)
    except Exception as e:  # Pillow raises OSError, ValueError, DecompressionBombError, SyntaxError...
        raise UserError(f"{path}: cannot read PNG: {e}") from None
    alpha = None
    if has_alpha:
        alpha = arr[..., 3].copy()
        if mode == "scale":
            arr = arr[..., :3]
    if arr.ndim == 3:
        arr = arr.astype(np.float64).mean(axis=2).round().astype(np.uint8)  # map_server averages the channels
    return arr, 255, (alpha if mode == "scale" else None)


def _image_size(path: Path) -> tuple[int, int]:
    """(height, width) without decoding the raster."""
    data = _read_head(path, 1 << 16)
    if data[:8] == _PNG_MAGIC:
        from PIL import Image
        try:
            with Image.open(path) as im:  # lazy: reads the header only
                width, height = im.size
        except Exception as e:  # Pillow raises OSError, ValueError, DecompressionBombError, SyntaxError...
            raise UserError(f"{path}: cannot read PNG: {e}") from None
        return height, width
    try:
        _, width, height, _, _ = _pgm_header(data, str(path))
    except UserError:
        if len(data) < 1 << 16:
            raise
        _, width, height, _, _ = _pgm_header(read_input(path), str(path))  # comments longer than the head
    return height, width


def _read_head(path: Path, n: int) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(n)
    except FileNotFoundError:
        raise UserError(f"{path}: file not found") from None
    except OSError as e:
        raise UserError(f"{path}: cannot read: {e.strerror or e}") from None


# --------------------------------------------------------------------------- map YAML

@dataclass(frozen=True)
class MapMeta:
    image: Path
    resolution: float
    origin: tuple[float, float, float]
    negate: bool
    occupied_thresh: float
    free_thresh: float
    mode: str
    generation: str | None = None  # the save this YAML belongs to (None: not written by save_map)


def read_map_yaml(yaml_path: str | os.PathLike) -> MapMeta:
    """The fields of a map_server YAML, validated; the image path resolved against the YAML's directory."""
    yaml_path = Path(yaml_path)
    source = str(yaml_path)
    try:
        text = read_input(yaml_path).decode("utf-8")
    except UnicodeDecodeError as e:
        raise UserError(f"{source}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    entries = parse_flat_yaml(text, source)
    image = _field(entries, "image", source)
    if isinstance(image.raw, list) or not image.raw:
        raise UserError(f"{source}:{image.line}: field 'image' must be a file name, got {image.raw!r}")
    resolution = _number(entries, "resolution", source)
    why = limits.RESOLUTION.problem(resolution)
    if why is not None:
        raise UserError(f"{source}:{entries['resolution'].line}: field 'resolution' {why}")
    x0, y0, yaw = _number_list(entries, "origin", source, 3)
    for value in (x0, y0):
        why = limits.COORDINATE.problem(value)
        if why is not None:
            raise UserError(f"{source}:{entries['origin'].line}: field 'origin' {why}")
    if not abs(yaw) <= 1e-9:
        raise UserError(f"{source}:{entries['origin'].line}: field 'origin' has yaw {yaw}: rotated maps are not "
                        "supported (the grid is axis-aligned)")
    negate = _number(entries, "negate", source, default=0)
    if negate not in (0.0, 1.0):
        raise UserError(f"{source}:{entries['negate'].line}: field 'negate' must be 0 or 1, got {negate:g}")
    occ = _number(entries, "occupied_thresh", source, default=OCCUPIED_THRESH)
    free = _number(entries, "free_thresh", source, default=FREE_THRESH)
    if not 0.0 <= free <= occ <= 1.0:
        line = entries["free_thresh"].line if "free_thresh" in entries else entries.get("occupied_thresh").line
        raise UserError(f"{source}:{line}: fields 'free_thresh' {free} and 'occupied_thresh' {occ} must satisfy "
                        "0 <= free_thresh <= occupied_thresh <= 1")
    mode_entry = entries.get("mode")
    mode = "trinary" if mode_entry is None else str(mode_entry.raw)
    if mode not in ("trinary", "scale"):
        raise UserError(f"{source}:{mode_entry.line}: field 'mode' must be trinary or scale, got {mode!r}")
    return MapMeta(image=yaml_path.parent / image.raw, resolution=resolution, origin=(x0, y0, yaw),
                   negate=bool(negate), occupied_thresh=occ, free_thresh=free, mode=mode,
                   generation=_generation_in(text.encode("utf-8")))


def classify_grey(image: np.ndarray, maxval: int, *, negate: bool = False, occupied_thresh: float = OCCUPIED_THRESH,
                  free_thresh: float = FREE_THRESH) -> tuple[np.ndarray, np.ndarray]:
    """(occupied, free) boolean masks of grey values, with map_server's rule."""
    v = image.astype(np.float64)
    p = v / maxval if negate else (maxval - v) / maxval
    return p > occupied_thresh, p < free_thresh


def scale_probabilities(image: np.ndarray, maxval: int, *, negate: bool = False,
                        occupied_thresh: float = SCALE_OCCUPIED_THRESH,
                        free_thresh: float = SCALE_FREE_THRESH) -> np.ndarray:
    """P(occupied) of grey values as map_server's scale mode reads them, before it rounds to percent:
    1 above occupied_thresh, 0 below free_thresh, linear in between (float64)."""
    v = image.astype(np.float64)
    p = v / maxval if negate else (maxval - v) / maxval
    span = occupied_thresh - free_thresh
    inner = (p - free_thresh) / span if span > 0 else np.full(p.shape, 0.5)
    return np.where(p > occupied_thresh, 1.0, np.where(p < free_thresh, 0.0, np.clip(inner, 0.0, 1.0)))


def _read_map(yaml_path) -> tuple[GridSpec, np.ndarray, np.ndarray, np.ndarray, str]:
    """(grid, occupied, observed, P(occupied), mode) of a map_server map, rows flipped to grow with y.

    Trinary mode: P is 1 occupied, 0 free, 0.5 unknown. Scale mode: P as map_server reads it, unknown where
    the alpha channel is not opaque (nowhere in an image without one), occupied where P > 0.5.
    """
    with locked(lock_path(yaml_path), shared=True):  # never halfway through a writer's commit
        meta = read_map_yaml(yaml_path)
        check_map_set(yaml_path, meta)
        image, maxval, alpha = _read_image(meta.image, meta.mode)
    image = image[::-1]
    grid = GridSpec(origin=meta.origin[:2], resolution=meta.resolution, shape=image.shape)
    if meta.mode == "scale":
        p = scale_probabilities(image, maxval, negate=meta.negate, occupied_thresh=meta.occupied_thresh,
                                free_thresh=meta.free_thresh)
        observed = np.ones(image.shape, bool) if alpha is None else alpha[::-1] == 255
        occupied = observed & (p > 0.5)
        return grid, occupied, observed, np.where(observed, p, 0.5), meta.mode
    occupied, free = classify_grey(image, maxval, negate=meta.negate, occupied_thresh=meta.occupied_thresh,
                                   free_thresh=meta.free_thresh)
    return grid, occupied, occupied | free, np.where(occupied, 1.0, np.where(free, 0.0, 0.5)), meta.mode


def load_map_probabilities(yaml_path: str | os.PathLike) -> tuple[GridSpec, np.ndarray, np.ndarray, str]:
    """(grid, P(occupied) (ny, nx) float64, observed (ny, nx) bool, mode) of a map_server map: the image's
    probabilities in scale mode, 1 / 0 / 0.5 for occupied / free / unknown in trinary mode."""
    grid, _, observed, p, mode = _read_map(yaml_path)
    return grid, p, observed, mode


def grid_from_yaml(yaml_path: str | os.PathLike) -> GridSpec:
    """The grid of an existing map (origin, resolution, size from the image header)."""
    with locked(lock_path(yaml_path), shared=True):
        meta = read_map_yaml(yaml_path)
        check_map_set(yaml_path, meta)
        height, width = _image_size(meta.image)
    return GridSpec(origin=meta.origin[:2], resolution=meta.resolution, shape=(height, width))


def load_map(yaml_path: str | os.PathLike) -> tuple[GridSpec, np.ndarray, np.ndarray]:
    """(grid, labels (ny, nx) uint8 with 1 = occupied, observed (ny, nx) bool) of a map_server map.

    Rows are flipped back so that row iy grows with y, as in `GridSpec`. A map written by
    `save_map` whose files come from different saves is refused (see `check_map_set`).
    A scale-mode map (`values="probability"`) is occupied where its P(occupied) > 0.5.
    """
    grid, occupied, observed, _, _ = _read_map(yaml_path)
    return grid, occupied.astype(np.uint8), observed


# --------------------------------------------------------------------------- generation ids

def lock_path(prefix: str | os.PathLike) -> Path:
    """The lock file beside a map (`.PREFIX.lock`) that serialises its writers and readers."""
    prefix = _map_prefix(prefix)
    return prefix.with_name(f".{prefix.name}.lock")


def _generation_in(text: bytes) -> str | None:
    m = _GENERATION_RE.search(text)
    return m.group(1).decode("ascii") if m else None


def _file_generation(path: Path) -> str | None:
    """The generation id one file of a map set carries, or None."""
    if path.suffix.lower() == ".npz":
        try:
            with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:  # our handle: closed on any error
                return str(z["generation"]) if "generation" in z.files else None
        except Exception as e:  # a damaged zip raises anything from BadZipFile to EOFError
            raise UserError(f"{path}: not a readable NPZ map: {e}") from None
    head = _read_head(path, 1 << 16)
    if head[:8] == _PNG_MAGIC:
        from PIL import Image
        try:
            with Image.open(path) as im:  # text chunks before the image data are read with the header
                value = im.info.get(GENERATION_KEY)
        except Exception as e:
            raise UserError(f"{path}: cannot read PNG: {e}") from None
        return value if isinstance(value, str) else None
    try:
        offset = _pgm_header(head, str(path))[4]
    except UserError:
        return None  # not a PGM we can read the header of: the image reader says why
    return _generation_in(head[:offset])


def check_map_set(yaml_path: str | os.PathLike, meta: MapMeta) -> None:
    """Refuse a map whose YAML, image, PNG and NPZ carry different generation ids, naming the odd one out.

    Only maps written by save_map carry ids; a YAML without one (map_server, GIMP) is not checked.
    """
    if meta.generation is None:
        return
    yaml_path = Path(yaml_path)
    prefix = _map_prefix(yaml_path)
    files = {yaml_path: meta.generation, meta.image: _file_generation(meta.image)}
    for kind in (".pgm", ".png", ".npz"):
        sibling = prefix.with_name(prefix.name + kind)
        if sibling not in files and sibling.exists():
            files[sibling] = _file_generation(sibling)
    counts = Counter(files.values())
    if len(counts) == 1:
        return
    # The id most files agree on is the set; ties go to the YAML's, the file a reader opens first.
    ref = max(counts, key=lambda g: (counts[g], g == meta.generation))
    odd = [p for p, g in files.items() if g != ref]
    others = [p.name for p, g in files.items() if g == ref]
    what = ", ".join(f"{p.name} ({'no generation id' if files[p] is None else 'generation ' + files[p]})"
                     for p in odd)
    raise UserError(f"{yaml_path}: map files from different saves: {what} out of step with "
                    f"{', '.join(others)} (generation {ref}); an interrupted or racing save? save the map again, "
                    f"or delete the '# {GENERATION_KEY}' line of the YAML to use the files as they are")


# --------------------------------------------------------------------------- save_map

RECORD_KEY = "slam_ogm record"  # the YAML comment line that carries a map's record (mapping.record)
_MADE_BY_KEY = "slam_ogm made by"


def yaml_comment(record: dict) -> str:
    """Comment lines for the map's YAML: a summary to read and the record in one JSON line."""
    cfg = record["config"]
    model = ", ".join(f"{k}={v}" for k, v in cfg["model"].items())
    options = ", ".join(f"{k}={v}" for k, v in cfg["options"].items())
    made_by = (f"# {_MADE_BY_KEY}: slam_ogm {record['version']}, method {cfg['method']} ({options or 'no options'}), "
               f"model {model}, seed {cfg['seed']}")
    return made_by + "\n" + f"# {RECORD_KEY}: " + json.dumps(record, sort_keys=True, separators=(",", ":")) + "\n"


def grey_image(grid: GridSpec, labels: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """(ny, nx) uint8 map_server image, row 0 at the top; unobserved cells are unknown whatever their label."""
    labels = _as_grid(labels, grid, "labels")
    observed = _as_grid(observed, grid, "observed").astype(bool)
    if np.any((labels != 0) & (labels != 1)):
        raise ValueError("labels must be 0 (free) or 1 (occupied)")
    img = np.full(grid.shape, UNKNOWN_GREY, dtype=np.uint8)
    img[observed & (labels == 1)] = OCCUPIED_GREY
    img[observed & (labels == 0)] = FREE_GREY
    return img[::-1].copy()


def probability_image(grid: GridSpec, probabilities: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """(ny, nx, 4) uint8 RGBA image of map_server's scale mode, row 0 at the top: grey rint(255 (1 - P)),
    opaque where observed; unknown cells transparent (grey 205 beneath, for viewers that drop the alpha)."""
    p = _as_grid(np.asarray(probabilities, np.float64), grid, "probabilities")
    observed = _as_grid(observed, grid, "observed").astype(bool)
    if not np.all(np.isfinite(p[observed])):
        raise ValueError("probabilities must be finite where observed")
    grey = np.rint(255.0 * (1.0 - np.clip(np.nan_to_num(p, nan=0.5), 0.0, 1.0))).astype(np.uint8)
    grey = np.where(observed, grey, np.uint8(UNKNOWN_GREY))
    img = np.empty(grid.shape + (4,), np.uint8)
    img[..., 0] = img[..., 1] = img[..., 2] = grey
    img[..., 3] = np.where(observed, 255, 0)
    return img[::-1].copy()


def _as_grid(arr: np.ndarray, grid: GridSpec, name: str) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.shape not in ((grid.n_cells,), grid.shape):
        raise ValueError(f"{name} must have shape ({grid.n_cells},) or {grid.shape}, got {arr.shape}")
    return arr.reshape(grid.shape)


def _png_scale(grid: GridSpec) -> int:
    return int(min(_PNG_MAX_SCALE, max(1, math.ceil(_PNG_MIN_SIDE / max(grid.shape)))))


def _write_png(f: IO, image: np.ndarray, scale: int, generation: str | None = None) -> None:
    from PIL import Image
    from PIL.PngImagePlugin import PngInfo
    if scale > 1:
        image = np.repeat(np.repeat(image, scale, axis=0), scale, axis=1)  # nearest neighbour: cells stay crisp
    info = PngInfo()
    if generation is not None:
        info.add_text(GENERATION_KEY, generation)
    Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(f, format="PNG", pnginfo=info)


def _write_npz(f: IO, arrays: dict[str, np.ndarray]) -> None:
    np.savez_compressed(f, **arrays)


def _write_text(f: IO, text: str) -> None:
    f.write(text)


def _map_prefix(prefix: str | os.PathLike) -> Path:
    prefix = Path(prefix)
    return prefix.with_suffix("") if prefix.suffix.lower() in MAP_SUFFIXES else prefix


def _npz_arrays(grid: GridSpec, labels: np.ndarray, observed: np.ndarray, probabilities: np.ndarray | None,
                result, extra: dict | None) -> dict[str, np.ndarray]:
    arrays: dict[str, np.ndarray] = {
        "format_version": np.array(NPZ_FORMAT_VERSION),
        "labels": labels.astype(np.uint8),
        "observed": observed.astype(bool),
        "origin": np.array(grid.origin, dtype=np.float64),
        "resolution": np.array(grid.resolution, dtype=np.float64),
        "shape": np.array(grid.shape, dtype=np.int64),
    }
    if probabilities is None and result is not None and result.marginals is not None:
        probabilities = result.marginals
    if probabilities is not None:
        arrays["probabilities"] = _as_grid(probabilities, grid, "probabilities").astype(np.float32)
    if result is not None:
        trace = np.asarray(result.trace, dtype=np.float64).reshape(-1, len(TRACE_COLUMNS))
        summary = {"method": result.method, "energy": float(result.energy), "bound": float(result.bound),
                   "gap": float(result.gap), "info": result.info, "trace_columns": list(TRACE_COLUMNS)}
        arrays.update({
            "trace": trace,
            "trace_columns": np.array(TRACE_COLUMNS),
            "method": np.array(result.method),
            "energy": np.array(summary["energy"]),
            "bound": np.array(summary["bound"]),
            "gap": np.array(summary["gap"]),
            "result_json": np.array(json.dumps(jsonable(summary), sort_keys=True)),
        })
    leftovers = {}
    for key, value in (extra or {}).items():
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", str(key)):
            raise ValueError(f"extra key {key!r} must be an identifier")
        arr = None if isinstance(value, dict) or value is None else np.asarray(value)
        if arr is None or arr.dtype == object:
            leftovers[key] = value
        else:
            arrays[f"extra_{key}"] = arr
    if leftovers:
        arrays["extra_json"] = np.array(json.dumps(jsonable(leftovers), sort_keys=True))
    return arrays


def save_map(prefix: str | os.PathLike, grid: GridSpec, labels: np.ndarray, observed: np.ndarray, *,
             probabilities: np.ndarray | None = None, result=None, extra: dict | None = None,
             record: dict | None = None, png_scale: int | None = None, values: str = "trinary") -> dict[str, Path]:
    """Write PREFIX.pgm, PREFIX.yaml (map_server), PREFIX.png (for viewing) and PREFIX.npz (everything).

    labels (N,) or (ny, nx), 1 = occupied; observed: cells any ray touched (the rest are unknown).
    probabilities: P(occupied) per cell, stored in the NPZ only (default: `result.marginals`).
    result: a `solvers.base.Result`, whose trace and summary go to the NPZ.
    extra: more NPZ entries; arrays are stored as `extra_<key>`, anything else in `extra_json`.
    record: what made the map (`mapping.record.map_record`): NPZ field `record_json` and comment lines
    of the YAML, so that the map's energy can be recomputed from its files and its log.
    png_scale: nearest-neighbour upscaling of the PNG (default: enough for a 512 px side, at most 16).
    values: "trinary" (the YAML names the PGM, trinary mode) or "probability": the YAML names PREFIX.png in
    scale mode, which holds P(occupied) (`probabilities`, else `result.marginals`, else the labels as 1 and 0),
    one RGBA pixel a cell (no upscaling: map_server reads it), unknown cells transparent; the PGM stays trinary.
    The NPZ stores only probabilities the method computed, never labels turned into them.
    A suffix such as .yaml on `prefix` is dropped. All four files appear together or not at all,
    with one generation id; concurrent savers of one prefix take turns (lock file `.PREFIX.lock`).
    Returns {"pgm", "yaml", "png", "npz"} -> path.
    """
    prefix = _map_prefix(prefix)
    labels = _as_grid(labels, grid, "labels")
    observed = _as_grid(observed, grid, "observed")
    image = grey_image(grid, labels, observed)
    if values not in VALUES:
        raise UserError(f"values must be one of {', '.join(VALUES)}, got {values!r}")
    paths = {kind: prefix.with_name(prefix.name + "." + kind) for kind in ("pgm", "yaml", "png", "npz")}
    generation = secrets.token_hex(8)  # one id in all four files, so a reader can tell a mixed set
    arrays = _npz_arrays(grid, labels, observed, probabilities, result, extra)
    scale_image = None
    if values == "probability":
        stored = arrays.get("probabilities")
        source = "the method's probabilities" if stored is not None else \
            "the labels as P = 1 and 0 (the method computes no probabilities)"
        scale_image = probability_image(grid, stored if stored is not None else label_probabilities(labels, observed),
                                        observed)
        header = f"# {VALUES_KEY}: probability, from {source}; unknown cells are transparent\n"
        fields = {"image": paths["png"].name, "mode": "scale", "occupied_thresh": SCALE_OCCUPIED_THRESH,
                  "free_thresh": SCALE_FREE_THRESH}
    else:
        header = ""
        fields = {"image": paths["pgm"].name, "mode": "trinary", "occupied_thresh": OCCUPIED_THRESH,
                  "free_thresh": FREE_THRESH}
    yaml_text = f"# {GENERATION_KEY}: {generation}\n" + header + (yaml_comment(record) if record else "") + \
        dump_flat_yaml({
            "image": fields["image"],
            "resolution": grid.resolution,
            "origin": [grid.origin[0], grid.origin[1], 0.0],
            "negate": 0,
            "occupied_thresh": fields["occupied_thresh"],
            "free_thresh": fields["free_thresh"],
            "mode": fields["mode"],
        })
    arrays["generation"] = np.array(generation)
    arrays["values"] = np.array(values)
    if record is not None:
        arrays["record_json"] = np.array(json.dumps(jsonable(record), sort_keys=True))
    scale = _png_scale(grid) if png_scale is None else int(png_scale)
    if scale_image is not None:
        scale = 1  # map_server's image: one pixel a cell
    if scale < 1 or grid.n_cells * scale * scale > _PNG_MAX_PIXELS:
        raise UserError(f"PNG scale must be a positive integer giving at most {_PNG_MAX_PIXELS} pixels, "
                        f"got {png_scale} for a {grid.nx} x {grid.ny} grid")
    comment = (f"slam_ogm {result.method}" if result is not None else "slam_ogm") + f"\n{GENERATION_KEY} {generation}"
    with AtomicFileSet(lock=lock_path(prefix)) as files:
        with files.open(paths["pgm"]) as f:
            write_pgm(f, image, comment=comment)
        with files.open(paths["yaml"], "w") as f:
            _write_text(f, yaml_text)
        with files.open(paths["png"]) as f:
            _write_png(f, image if scale_image is None else scale_image, scale, generation)
        with files.open(paths["npz"]) as f:
            _write_npz(f, arrays)
    return paths


def load_map_npz(path: str | os.PathLike) -> dict[str, Any]:
    """The NPZ of `save_map` as a dict: grid, labels, observed, probabilities?, trace, method, ..., extra."""
    path = Path(path)
    try:
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:  # our handle: closed on any error
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise UserError(f"{path}: file not found") from None
    except UserError:
        raise
    except Exception as e:  # a damaged zip raises anything from BadZipFile to EOFError and zlib.error
        raise UserError(f"{path}: not a readable NPZ map: {e}") from None
    for key in ("labels", "observed", "origin", "resolution", "shape"):
        if key not in data:
            raise UserError(f"{path}: NPZ map lacks field {key!r}")
    out: dict[str, Any] = {
        "grid": GridSpec(origin=tuple(data["origin"]), resolution=float(data["resolution"]),
                         shape=tuple(data["shape"])),
        "labels": data["labels"], "observed": data["observed"], "extra": {},
    }
    for key, value in data.items():
        if key.startswith("extra_") and key != "extra_json":
            out["extra"][key[len("extra_"):]] = value
        elif key in ("method", "values"):
            out[key] = str(value)
        elif key in ("energy", "bound", "gap"):
            out[key] = float(value)
        elif key == "trace_columns":
            out[key] = tuple(str(c) for c in value)
        elif key == "result_json":
            out["result"] = json.loads(str(value))
        elif key == "record_json":
            out["record"] = json.loads(str(value))
        elif key in ("probabilities", "trace"):
            out[key] = value
    if "extra_json" in data:
        out["extra"].update(json.loads(str(data["extra_json"])))
    return out
