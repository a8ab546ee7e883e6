"""Run logs: CSV files with a fixed header, TensorBoard scalars under '<csv name>/<column>', console.

A resumed run truncates every CSV to the rows it had at its checkpoint and restarts TensorBoard with
purge_step at the checkpoint's step (re-emitting the kept rows logged at that step), so the logs read as
if the run had never stopped."""

import collections
import csv
import math
import time
import uuid
from pathlib import Path

from common.files import atomic_write

PREVIEW = 2  # TensorBoard's evaluation GIF: every 2nd frame, at half the width and height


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
            atomic_write(path, lambda f: f.write("".join(lines[: keep_rows + 1]).encode()))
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
    resume: (row counts per table, step) of a checkpoint to continue from; elapsed: the wall-clock seconds of its
    earlier parts, so that `start` is the run's start over all its resumes."""

    def __init__(self, run_dir: Path, tables: dict, resume: tuple = None, elapsed: float = 0.0, track: dict = None):
        from torch.utils.tensorboard import SummaryWriter

        self.start = time.time() - elapsed
        self.run_dir = run_dir
        self.wandb = None if track is None else start_wandb(run_dir, **track)

        rows, step = resume if resume else ({}, None)
        self.tables = {
            name: CSVLog(run_dir / f"{name}.csv", cols, rows.get(name) if resume else None)
            for name, cols in tables.items()
        }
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
        scalars = {
            f"{table}/{key}": value
            for key, value in row.items()
            if key != "step" and isinstance(value, (int, float)) and not isinstance(value, bool)
        }
        for tag, value in scalars.items():
            self.tb.add_scalar(tag, value, step)
        if self.wandb is not None:
            self.wandb.log(scalars, step=step)

    def log(self, table: str, row: dict, step: int) -> None:
        self.tables[table].write(row)
        self._scalars(table, row, step)

    def video(self, tag: str, frames, step: int, fps: int = 30) -> None:
        """A preview of frames (T, H, W, 3) uint8 as an animated GIF in TensorBoard's images (what add_video writes,
        without moviepy): every PREVIEW-th frame at 1/PREVIEW of the size, so that an episode's GIF stays a small
        part of the event file and of the run's time (docs/outputs.md); the mp4 in videos/ keeps every frame."""
        import io

        from PIL import Image
        from tensorboard.compat.proto.summary_pb2 import Summary

        images = [Image.fromarray(f).reduce(PREVIEW) for f in frames[::PREVIEW]]
        gif = io.BytesIO()
        duration = 1000 * PREVIEW // fps
        images[0].save(gif, format="GIF", save_all=True, append_images=images[1:], duration=duration, loop=0)
        (w, h), c = images[0].size, frames.shape[-1]
        image = Summary.Image(height=h, width=w, colorspace=c, encoded_image_string=gif.getvalue())
        self.tb._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)

    def close(self) -> None:
        for t in self.tables.values():
            t.close()
        self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()


def start_wandb(run_dir: Path, project: str, entity, group: str, name: str, config: dict):
    """A Weights & Biases run of --track, its files under run_dir/wandb. Its id is kept in run_dir/wandb_id, so a
    resumed run continues the same W&B run."""
    import wandb

    id_file = run_dir / "wandb_id"
    if not id_file.exists():
        id_file.write_text(uuid.uuid4().hex[:12] + "\n")
    run_id = id_file.read_text().strip()
    return wandb.init(
        project=project,
        entity=entity,
        group=group,
        name=name,
        config=config,
        dir=str(run_dir),
        id=run_id,
        resume="allow",
    )


class UpdateMetrics:
    """The SAC update metrics of the episode in progress, kept as device tensors and read once per episode."""

    def __init__(self, device):
        self.device = device
        self.values = collections.defaultdict(list)

    def add(self, out) -> None:
        """One update's dict of 0-d tensors (None: nothing)."""
        for k, v in (out or {}).items():
            self.values[k].append(v)

    def means(self) -> dict:
        """The episode's mean of each metric (one host sync); the next episode starts empty."""
        import torch

        row = {k: torch.stack(v).float().mean().item() for k, v in self.values.items()}
        self.values.clear()
        return row

    def state_dict(self) -> dict:
        import torch

        return {k: torch.stack(v).cpu() for k, v in self.values.items()}

    def load_state_dict(self, state: dict) -> None:
        self.values.clear()
        self.values.update({k: list(v.to(self.device)) for k, v in state.items()})


def write_mp4(path: Path, frames, fps: int) -> None:
    """frames (T, H, W, 3) uint8 as an H.264 mp4 that browsers play (yuv420p, moov atom first), written whole or
    not at all (a temporary file renamed)."""
    import imageio_ffmpeg

    h, w = frames.shape[1:3]
    tmp = Path(path).with_suffix(".tmp.mp4")
    writer = imageio_ffmpeg.write_frames(
        str(tmp),
        (w, h),
        fps=fps,
        codec="libx264",
        pix_fmt_out="yuv420p",
        output_params=["-movflags", "+faststart"],
        macro_block_size=8,
    )
    writer.send(None)
    for frame in frames:
        writer.send(frame.tobytes())
    writer.close()
    tmp.replace(path)


def clock(seconds) -> str:
    """h:mm:ss, or '-' when unknown."""
    if seconds is None or not math.isfinite(seconds):
        return "-"
    s = int(seconds)
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class Console:
    """What a person watching a run sees. On a terminal a tqdm bar; elsewhere (tee, Slurm, nohup) a progress line
    every `every` seconds. Both show the phase, its steps/s over the last `window` seconds, the time left (each
    phase's remaining steps at the current phase's rate: the seed phase is fast, pre-training and SAC cost about the
    same per step), the last evaluation and the feedback used. `line` prints a line of its own (sessions, evals).
    phases: {name: the step it ends at}, in time order; the last ends at the run's total."""

    def __init__(self, phases: dict, initial: int, every: float, max_feedback: int, window: float = 120.0):
        from tqdm import tqdm

        self.phases, self.every, self.max_feedback, self.window = phases, every, max_feedback, window
        self.total = list(phases.values())[-1]
        self.bar = tqdm(
            total=self.total,
            initial=initial,
            unit="step",
            dynamic_ncols=True,
            disable=None,
            mininterval=1.0,
            bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]",
        )
        self.samples = collections.deque()  # (time, step) in the current phase, about one a second
        self.rate = None
        self.last_line = time.time()

    def phase(self, step: int) -> str:
        return next((name for name, end in self.phases.items() if step < end), list(self.phases)[-1])

    def eta(self, step: int):
        """Seconds left, or None while the phase has no rate yet or is the (fast, short) first one."""
        if not self.rate or self.phase(step) == next(iter(self.phases)):
            return None
        return (self.total - step) / self.rate

    def status(self, step: int, last_eval: float, feedback: int) -> str:
        rate = "-" if self.rate is None else f"{self.rate:.1f}"
        text = f"{self.phase(step)} {rate} steps/s eta={clock(self.eta(step))} eval=" + (
            "-" if math.isnan(last_eval) else f"{last_eval:.1f}"
        )
        return text + (f" feedback={feedback}/{self.max_feedback}" if self.max_feedback else "")

    def tick(self, step: int, last_eval: float, feedback: int) -> None:
        """After each env step (a vector of envs: after each of its steps), at `step` steps in all."""
        self.bar.update(step - self.bar.n)
        now = time.time()
        if self.samples and now - self.samples[-1][0] < 1.0:
            return
        if self.samples and self.phase(self.samples[-1][1]) != self.phase(step):
            self.samples.clear()  # a new phase: its own rate
            self.rate = None
        self.samples.append((now, step))
        while now - self.samples[0][0] > self.window:
            self.samples.popleft()
        (t0, s0) = self.samples[0]
        if now > t0:
            self.rate = (step - s0) / (now - t0)
        status = self.status(step, last_eval, feedback)
        self.bar.set_postfix_str(status, refresh=False)
        if self.bar.disable and now - self.last_line >= self.every:
            self.last_line = now
            print(f"step {step}/{self.total} {status}", flush=True)

    def line(self, text: str) -> None:
        if self.bar.disable:
            print(text, flush=True)
        else:
            self.bar.write(text)

    def close(self) -> None:
        self.bar.close()
