"""``hilctl study run STUDY.toml``: Monte-Carlo over virtual patients, on Dask.

A study draws each patient's scenario from distributions over dotted keys of a scenario
file (``"plant.stiffness_n_per_mm2"``), reproducible from (study seed, patient index), and
runs every arm on it, beside ``none`` (the patient's own baseline for the reduction).

- :mod:`.schema`: the study file;
- :mod:`.patients`: loading it, and each patient drawn;
- :mod:`.runner`: the runs on Dask, one lockstep insertion per (patient, arm);
- :mod:`.outputs`: ``results.csv`` and ``summary.json``;
- :mod:`.report`: ``report.md`` and its plots.

Output ``OUT/<name>-<UTC time>/``: ``runs.jsonl`` (each finished run as it lands: what
``--resume`` continues from), ``results.csv``, ``summary.json``, ``report.md`` with its
plots, and ``patients/NNNN.toml``, the resolved scenario of every patient.
"""

from hilctl.experiments.study.patients import (
    draw_patient,
    load_study,
    patient_scenario,
    patient_seed,
)
from hilctl.experiments.study.runner import connect, run_one, run_study
from hilctl.experiments.study.schema import BASELINE, Study

__all__ = [
    "BASELINE",
    "Study",
    "connect",
    "draw_patient",
    "load_study",
    "patient_scenario",
    "patient_seed",
    "run_one",
    "run_study",
]
