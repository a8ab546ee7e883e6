"""Run logs: CSV files with a fixed header, TensorBoard scalars under '<csv name>/<column>', console.

A resumed run truncates every CSV to the rows it had at its checkpoint and restarts TensorBoard with
purge_step at the checkpoint's step (re-emitting the kept rows logged at that step), so the logs read as
if the run had never stopped."""
import csv
import math
import os
from pathlib import Path


class CSVLog:
    """Appends rows with a fixed column order; a missing or NaN value is written as an empty cell.
    keep_rows: resume an existing file, keeping its header and first keep_rows rows."""

    def __init__(self, path: Path, columns, keep_rows: int = None):
        self.columns, self.rows = list(columns), 0
        if keep_rows is None:
            self._file = open(path, "w", newline="")
            self._writer = csv.writer(self._file)
            self._writer.writerow(self.columns)
        else:
            with open(path, newline="") as f:
                lines = f.readlines()
            if not lines or next(csv.reader(lines[:1])) != self.columns or len(lines) - 1 < keep_rows:
                raise ValueError(f"{path} does not match its checkpoint (header or row count)")
            tmp = path.with_name(path.name + ".tmp")
            with open(tmp, "w", newline="") as f:
                f.writelines(lines[:keep_rows + 1])
                f.flush()
                os.fsync(f.fileno())
            tmp.replace(path)
            self.rows = keep_rows
            self._file = open(path, "a", newline="")
            self._writer = csv.writer(self._file)
        self._file.flush()

    def write(self, row: dict) -> None:
        unknown = set(row) - set(self.columns)
        if unknown:
            raise KeyError(f"columns not in {self._file.name}: {sorted(unknown)}")
        cells = []
        for c in self.columns:
            v = row.get(c)
            cells.append("" if v is None or (isinstance(v, float) and math.isnan(v)) else v)
        self._writer.writerow(cells)
        self._file.flush()
        self.rows += 1

    def close(self) -> None:
        self._file.close()


class RunLogger:
    """One CSV per table (train, eval, sessions) plus TensorBoard events under run_dir/tb.
    resume: (row counts per table, step) of a checkpoint to continue from."""

    def __init__(self, run_dir: Path, tables: dict, resume: tuple = None):
        from torch.utils.tensorboard import SummaryWriter

        rows, step = resume if resume else ({}, None)
        self.tables = {name: CSVLog(run_dir / f"{name}.csv", cols, rows.get(name) if resume else None)
                       for name, cols in tables.items()}
        self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=step)
        if resume:
            for name in tables:
                with open(run_dir / f"{name}.csv", newline="") as f:
                    for row in csv.DictReader(f):
                        if int(row["step"]) >= step:  # logged at the checkpoint's step, before it: purged, re-emit
                            self._scalars(name, {k: float(v) for k, v in row.items() if v != ""}, step)

    def row_counts(self) -> dict:
        return {name: t.rows for name, t in self.tables.items()}

    def _scalars(self, table: str, row: dict, step: int) -> None:
        for key, value in row.items():
            if key != "step" and isinstance(value, (int, float)) and not isinstance(value, bool):
                self.tb.add_scalar(f"{table}/{key}", value, step)

    def log(self, table: str, row: dict, step: int) -> None:
        self.tables[table].write(row)
        self._scalars(table, row, step)

    def close(self) -> None:
        for t in self.tables.values():
            t.close()
        self.tb.close()
