"""Run logs: CSV files with a fixed header, TensorBoard scalars under '<csv name>/<column>', console."""
import csv
import math
from pathlib import Path


class CSVLog:
    """Appends rows with a fixed column order; a missing or NaN value is written as an empty cell."""

    def __init__(self, path: Path, columns):
        self.columns = list(columns)
        self._file = open(path, "w", newline="")
        self._writer = csv.writer(self._file)
        self._writer.writerow(self.columns)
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

    def close(self) -> None:
        self._file.close()


class RunLogger:
    """One CSV per table (train, eval, sessions) plus TensorBoard events under run_dir/tb."""

    def __init__(self, run_dir: Path, tables: dict):
        from torch.utils.tensorboard import SummaryWriter

        self.tables = {name: CSVLog(run_dir / f"{name}.csv", cols) for name, cols in tables.items()}
        self.tb = SummaryWriter(str(run_dir / "tb"))

    def log(self, table: str, row: dict, step: int) -> None:
        self.tables[table].write(row)
        for key, value in row.items():
            if key != "step" and isinstance(value, (int, float)) and not isinstance(value, bool):
                self.tb.add_scalar(f"{table}/{key}", value, step)

    def close(self) -> None:
        for t in self.tables.values():
            t.close()
        self.tb.close()

