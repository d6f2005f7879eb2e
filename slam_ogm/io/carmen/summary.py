"""What the CARMEN reader found in a log and what it had to skip: one headline, or a few lines for the CLI."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from .no_return import NoReturnCluster


@dataclass
class CarmenSummary:
    """What read_carmen found in a log, and what it had to skip."""

    path: str
    laser_message: str = ""
    n_lines: int = 0
    messages: dict[str, int] = field(default_factory=dict)
    unknown: dict[str, int] = field(default_factory=dict)
    n_unknown: int = 0
    n_comments: int = 0
    n_malformed: int = 0
    malformed: list[str] = field(default_factory=list)
    malformed_lines: list[int] = field(default_factory=list)
    truncated: bool = False
    n_skipped_beam_count: int = 0
    n_skipped_geometry: int = 0
    n_skipped_no_pose: int = 0
    n_params: int = 0
    angle_spacing: str = ""
    laser_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    max_range: float = 0.0
    max_range_source: str = ""
    no_return_value: float | None = None
    no_return_cluster: "NoReturnCluster | None" = None
    n_no_return: int = 0
    n_readings: int = 0
    n_scans: int = 0
    n_beams: int = 0
    laser_offset_source: str = ""
    odometry_equals_poses: bool = False
    notes: list[str] = field(default_factory=list)

    def headline(self) -> str:
        """One line: what was read, the max range chosen and how many readings it makes no-returns."""
        share = 100.0 * self.n_no_return / max(1, self.n_readings)
        skipped = self.n_skipped_beam_count + self.n_skipped_geometry
        extra = f"; skipped {skipped} scans of another beam layout" if skipped else ""
        extra += f"; skipped {self.n_malformed} malformed lines" if self.n_malformed else ""
        return (f"{Path(self.path).name}: {self.n_scans} scans x {self.n_beams} beams from {self.laser_message}; "
                f"max range {self.max_range:g} m ({self.max_range_source}): {self.n_no_return} no-return "
                f"readings ({share:.2g} %); laser offset {self.laser_offset[0]:g} m ({self.laser_offset_source})"
                f"{extra}")

    def describe(self) -> str:
        """A few human-readable lines for logs and the CLI."""
        used = self.messages.get(self.laser_message, 0)
        lines = [f"{self.path}: {self.n_lines} lines, scans from {self.laser_message} ({used} messages)",
                 "  messages: " + ", ".join(f"{k} {v}" for k, v in sorted(self.messages.items()))]
        if self.n_unknown:
            lines.append(f"  skipped {self.n_unknown} unknown messages: "
                         + ", ".join(f"{k} {v}" for k, v in sorted(self.unknown.items())))
        if self.n_malformed:
            lines.append(f"  skipped {self.n_malformed} malformed lines, first: " + "; ".join(self.malformed))
        for count, what in ((self.n_skipped_beam_count, "with a beam count other than the first scan's"),
                            (self.n_skipped_geometry, "with beam angles other than the first scan's"),
                            (self.n_skipped_no_pose, "before any ODOM/TRUEPOS pose")):
            if count:
                lines.append(f"  skipped {count} scans {what}")
        no_ret = "none found" if self.no_return_cluster is None else self.no_return_cluster.describe()
        lines.append(f"  max range {self.max_range:g} m ({self.max_range_source}), no-return value in data: "
                     f"{no_ret}, {self.n_no_return} no-return readings; angle spacing {self.angle_spacing}; "
                     f"laser offset {self.laser_offset}")
        lines.extend(f"  note: {n}" for n in self.notes)
        return "\n".join(lines)
