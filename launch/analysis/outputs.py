"""A run's files as it goes: the time series streamed in chunks, summary.json checkpointed.

    OUT/timeseries.arrows  the record-rate series (the keys of timeseries.npz), one Arrow IPC record
                           batch per Recorder chunk (at most CHUNK_S of simulated time), appended while
                           the run runs: readable mid-run, and after a crash every whole batch is there
    OUT/timeseries.npz     the same series once the run has ended (the finished format); the stream
                           is then removed
    OUT/summary.json       rewritten at every chunk, atomically, with status "failed" and an error
                           saying the run is unfinished (true if the process is killed right then),
                           then the final summary at the end

So a SIGKILL of the process that records loses at most the last chunk, and leaves a summary
that says what happened. Each write is one batch of rows (about 100 at 100 Hz) once per chunk,
never per step. ``corral report`` reads either form (:func:`launch.analysis.figures.load_run`).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import queue
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

__all__ = ["STREAM", "SeriesStream", "read_series_stream", "write_json_atomic", "RunWriter", "clean_json",
           "write_outputs"]

STREAM = "timeseries.arrows"
_FORMAT = b"corral.timeseries/1"


def clean_json(obj):
    """JSON has no inf/NaN: write them as null."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: clean_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean_json(v) for v in obj]
    return obj


def write_json_atomic(path: Path, obj: dict) -> None:
    """``path`` holds either its old text or all of the new one, whenever the writer is killed."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(clean_json(obj), indent=2) + "\n")
    os.replace(tmp, path)


class SeriesStream:
    """OUT/timeseries.arrows: one Arrow IPC stream, a record batch per :meth:`append`.

    ``shapes``: each series' per-row shape (``()`` for a scalar); a row of shape S is stored as a
    fixed-size list of prod(S) values, S in the field's metadata.
    """

    def __init__(self, path: Path, shapes: dict[str, tuple]):
        self.shapes = shapes
        fields = []
        for key, shape in shapes.items():
            kind = pa.bool_() if key == "inside" else pa.float64()
            size = int(np.prod(shape)) if shape else 0
            fields.append(pa.field(key, pa.list_(kind, size) if shape else kind,
                                   metadata={"shape": json.dumps(list(shape))}))
        self.schema = pa.schema(fields, metadata={"format": _FORMAT})
        self._file = pa.OSFile(str(path), "wb")
        self._writer = pa.ipc.new_stream(self._file, self.schema)

    def append(self, series: dict[str, list], start: int, stop: int) -> None:
        """Rows [start, stop) of the Recorder's series (lists of rows)."""
        cols = []
        for field in self.schema:
            rows = np.asarray(series[field.name][start:stop], dtype=bool if field.name == "inside" else np.float64)
            flat = pa.array(rows.reshape(-1))
            cols.append(pa.FixedSizeListArray.from_arrays(flat, field.type.list_size)
                        if self.shapes[field.name] else flat)
        self._writer.write_batch(pa.record_batch(cols, schema=self.schema))

    def close(self) -> None:
        self._writer.close()
        self._file.close()


def read_series_stream(path: Path) -> dict[str, np.ndarray]:
    """The series of a timeseries.arrows, as timeseries.npz holds them: every whole batch in it
    (a stream cut by a crash ends at its last whole batch). Raises OSError / pyarrow.ArrowInvalid
    if even its schema is unreadable."""
    with pa.OSFile(str(path), "rb") as f:
        reader = pa.ipc.open_stream(f)
        batches = []
        with contextlib.suppress(pa.ArrowInvalid, OSError):  # the last batch was being written when the writer died
            for batch in reader:
                batches.append(batch)
        table = pa.Table.from_batches(batches, schema=reader.schema)
    out = {}
    for field in table.schema:
        shape = tuple(json.loads(field.metadata[b"shape"]))
        col = table.column(field.name).combine_chunks()
        values = col.flatten() if shape else col
        dtype = bool if pa.types.is_boolean(values.type) else np.float64
        out[field.name] = np.asarray(values.to_numpy(zero_copy_only=False), dtype=dtype).reshape((len(col), *shape))
    return out


class RunWriter:
    """A Recorder's ``on_chunk``: streams its new rows and checkpoints summary.json as the run goes.

    The calling thread (the run's loop) only takes the chunk's numbers (the summary so far, which
    rows are new); a writer thread of its own does the I/O (one batch appended, one file
    replaced), so the lockstep never waits on the disk. ``extra``: the summary's engine-specific
    keys (as for Recorder.summary; a dict value is copied at each chunk); the checkpoint's counters
    come from ``recorder.counters_source`` when the engine sets it. A write that fails (disk full)
    is reported in ``error`` and the run goes on without it.
    """

    def __init__(self, out: Path, recorder, *, extra: dict | None = None):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "timeseries.npz").unlink(missing_ok=True)  # an earlier run's, in the same folder
        self.extra = dict(extra or {})
        self.t0 = time.perf_counter()
        self.written = 0
        self.error: str | None = None
        self.stream: SeriesStream | None = SeriesStream(self.out / STREAM, recorder.series_shapes())
        self._series = recorder.series
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._write, name="run-writer", daemon=True)
        self._thread.start()
        recorder.on_chunk = self
        self(recorder)  # a summary from the start: a process killed before its first chunk leaves one too

    def __call__(self, rec) -> None:
        if self.stream is None:
            return
        rows = rec.complete_rows
        counters = rec.counters_source() if rec.counters_source is not None else {}
        error = (f"unfinished: this is the checkpoint at t = {rec.t_last:.6g} s of {rec.steps * rec.dt:.6g} s, "
                 f"written by pid {os.getpid()}; that process ended before its final summary (killed?) "
                 f"unless it is still running")
        extra = {k: dict(v) if isinstance(v, dict) else v for k, v in self.extra.items()}
        summary = rec.summary(wall_s=time.perf_counter() - self.t0, counters=dict(counters), status="failed",
                              error=error, extra={**extra, "checkpoint_pid": os.getpid()})
        self._queue.put((self.written, rows, summary))
        self.written = rows

    def _write(self) -> None:
        while (item := self._queue.get()) is not None:
            start, stop, summary = item
            if self.error is not None:
                continue
            try:
                if stop > start:
                    self.stream.append(self._series, start, stop)
                write_json_atomic(self.out / "summary.json", summary)
            except OSError as err:
                self.error = f"{type(err).__name__}: {err}"

    def close(self) -> None:
        """Write what is queued, end the stream."""
        if self.stream is None:
            return
        self._queue.put(None)
        self._thread.join()
        with contextlib.suppress(OSError):
            self.stream.close()
        self.stream = None

    def finish(self, summary: dict, series: dict[str, np.ndarray]) -> None:
        """The finished format: timeseries.npz and the final summary.json; the stream is dropped."""
        self.close()
        if self.error:
            summary["stream_error"] = self.error
        write_outputs(self.out, summary, series)
        (self.out / STREAM).unlink(missing_ok=True)


def write_outputs(out: Path, summary: dict, series: dict[str, np.ndarray]) -> None:
    """OUT/timeseries.npz and OUT/summary.json, each replaced whole (never half-written)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / ".timeseries.tmp.npz"
    np.savez_compressed(tmp, **series)
    os.replace(tmp, out / "timeseries.npz")
    write_json_atomic(out / "summary.json", summary)

