"""`slam-ogm experiment`: the paper's Figures 2, 3 and 4 and a results table, with numbers (Sec. VII),
plus the map-quality measures: tolerant F1, held-out scan prediction, energy against F1.

Datasets (`datasets`): the Stage worlds "cave" and "hospital section" driven by the wander
simulator for two minutes (about 270,000 measurements, as the paper); the paper authors' own
recordings of those worlds at the paper's cell size; Radish logs with their corrected poses held
fixed and every 10th scan held out. Every method runs on the same ray graph for the same
CPU-time budget with the paper's settings (`runs`); `scoring` turns runs into table rows,
`findings` into sentences, `figures` into Figs. 2-4 and the rest, `report` into REPORT.md;
`main` runs it all.

Outputs under `out/`: traces/<dataset>_<method>.csv, fig2_dd_step_sizes.png,
fig3_energy_vs_time.png, fig4_maps.png, paper_comparison.png, energy_vs_f1.png,
maps/<dataset>_<method>.{pgm,yaml,png,npz}, results.json and REPORT.md.
"""

from . import datasets, figures, findings, report, runs, scoring  # noqa: F401
from .datasets import DATASETS, QUICK_DATASETS, Dataset, load_dataset  # noqa: F401
from .figures import returns_box  # noqa: F401
from .main import RESOLUTION, run_experiment  # noqa: F401
from .runs import DD_STEPS, PAPER_MODEL, MethodRun, method_config, run_method, warm_up, write_trace_csv  # noqa: F401
from .scoring import best_energy, rank_correlation, score_runs, seconds_to_reach  # noqa: F401
