"""One CSV per report table: every finished run's own figures, from which each report.md cell is recomputed.

``<root>/runs_<table>.csv`` (issue 22): one row per finished run of that table's specs, in
spec order; columns RUN_COLUMNS. ``overrides`` is the run's config overrides as compact JSON
(the variant: cluster rule, plan horizon, task threshold). The summed columns are sums of the
run's metrics.csv rows over every epoch; a cause column is empty for a run recorded before
failure causes existed. Nothing else is in these files: no pickles, plain text.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

from ..learning.failure_causes import FAILURE_CAUSES
from .grids import RunSpec

SPEC_COLUMNS = ("key", "task", "algo", "seed", "steps", "overrides")
RESULT_COLUMNS = (("train", "env_steps"), ("train", "cumulative_failures"), ("train", "final_return"),
                  ("train", "buffer_size"), ("eval", "return_mean"), ("eval", "failure_rate"), ("eval", "cost_mean"))
SUMMED_COLUMNS = ("interventions", "danger_steps", "lead_3plus", "plan_steps", "plans_ended", "plans_left_danger",
                  *(f"failures_{cause}" for cause in FAILURE_CAUSES))
RUN_COLUMNS = (*SPEC_COLUMNS, *(f"{part}_{name}" for part, name in RESULT_COLUMNS), *SUMMED_COLUMNS)


def run_row(spec: RunSpec, result: dict) -> dict:
    """The CSV row of one finished run (``result``: its result.json with its metrics ``rows``)."""
    row = {"key": spec.key, "task": spec.task, "algo": spec.algo, "seed": spec.seed, "steps": spec.steps,
           "overrides": json.dumps(result["spec"]["overrides"], sort_keys=True, separators=(",", ":"))}
    for part, name in RESULT_COLUMNS:
        row[f"{part}_{name}"] = result[part].get(name)
    for name in SUMMED_COLUMNS:
        values = [r.get(name) for r in result["rows"]]
        row[name] = "" if any(v in (None, "") for v in values) else sum(float(v) for v in values)
    return row


def write_run_tables(root, tables: dict[str, list[RunSpec]], results: dict[str, dict]) -> list[Path]:
    """Write root/runs_<table>.csv for every table (its finished runs only); returns the paths written."""
    root, written = Path(root), []
    for table, specs in tables.items():
        path = root / f"runs_{table}.csv"
        temporary = path.with_name(f".{path.name}.tmp")
        with temporary.open("w", newline="") as stream:
            writer = csv.DictWriter(stream, fieldnames=RUN_COLUMNS)
            writer.writeheader()
            seen = set()
            for spec in specs:
                if spec.key in results and spec.key not in seen:
                    seen.add(spec.key)
                    writer.writerow(run_row(spec, results[spec.key]))
        temporary.replace(path)
        written.append(path)
    return written


def read_run_table(path) -> list[dict]:
    """The rows of a runs_<table>.csv, numbers as floats (empty cells: None); ValueError on a foreign header."""
    with Path(path).open(newline="") as stream:
        reader = csv.DictReader(stream)
        if tuple(reader.fieldnames or ()) != RUN_COLUMNS:
            raise ValueError(f"{path}: not a safeplan run table (its header differs from RUN_COLUMNS)")
        rows = []
        for raw in reader:
            row = {}
            for key, value in raw.items():
                if key in ("key", "task", "algo"):
                    row[key] = value
                elif key == "overrides":
                    row[key] = json.loads(value)
                else:
                    row[key] = None if value == "" else float(value)
            rows.append(row)
    return rows
