"""scripts/simulate's outputs written while the run goes: any duration in bounded memory.

run.csv receives its rows chunk by chunk (the same bytes as one `runfiles.write_csv` of the
whole log). The summary is computed from the CSV rows, every m-th of them when there are more
than SUMMARY_ROWS (m recorded as ``summary_rows_every``), so memory stays bounded; run.mcap
(every control sample) is written as the rows arrive too (`offline_bag.OfflineBag`: the same
messages as `offline_bag.write_offline_mcap` of the whole log; in memory only the open chunk
(1 MB) and an index entry per finished chunk).
Before the run, `check_disk` refuses outputs that would not fit on the disk.
"""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np

from flexarm_msgs_cfg.params import ParameterError
from flexarm_msgs_cfg.scenario import Scenario

from ..recording import runfiles
from .simulation import CSV_COLUMNS, NCOL, period_ns, sample_count

SUMMARY_ROWS = 1 << 20          # at most this many rows (~226 MB) feed the summary
CSV_BYTES_PER_ROW = 24 * len(CSV_COLUMNS)   # "%.17g" of a negative float with exponent: 24 chars
MCAP_BYTES_PER_SAMPLE = 400     # six messages per sample and markers at 30 Hz (measured 371 B at 1 kHz)


def check_disk(out: Path, scen: Scenario, every: int, mcap: bool) -> None:
    """ParameterError when run.csv (and run.mcap) would need more than the free disk space."""
    samples = sample_count(scen)
    rows = (samples - 1) // every + 1
    need = rows * CSV_BYTES_PER_ROW + (samples * MCAP_BYTES_PER_SAMPLE if mcap else 0)
    probe = out if out.exists() else next((p for p in out.parents if p.exists()), Path("."))
    free = shutil.disk_usage(probe).free
    if need > free:
        raise ParameterError(
            f"{scen.name}: {scen.duration:g} s at {scen.controller.rate_hz:g} Hz is {samples:,} "
            f"samples: run.csv{' and run.mcap' if mcap else ''} would need up to "
            f"{need / 1e9:.3g} GB on disk, {free / 1e9:.3g} GB free in {probe}; thin with "
            "--log-rate, add --no-mcap or shorten --duration")


class StreamedRun:
    """The sink of `simulation.simulate` for scripts/simulate (rows at every control sample when
    ``keep_all``, written to run.mcap as they arrive, else already thinned to run.csv's rows)."""

    def __init__(self, out: Path, scen: Scenario, every: int, keep_all: bool):
        self.out, self.scen = out, scen
        self.every = every if keep_all else 1       # thinning still to do here
        samples = sample_count(scen)
        csv_rows = (samples - 1) // every + 1
        self.summary_every = max(1, math.ceil(csv_rows / SUMMARY_ROWS))
        self.kept = np.empty(((csv_rows - 1) // self.summary_every + 1, NCOL))
        self.n_in = self.n_csv = self.n_kept = 0
        self._fh = open(out / "run.csv", "w")
        self._fh.write(",".join(CSV_COLUMNS) + "\n")
        self.mcap = None
        if keep_all:
            from ..recording.offline_bag import OfflineBag
            try:
                self.mcap = OfflineBag(out / "run.mcap", scen, period_ns(scen.controller.rate_hz))
            except BaseException:
                self._fh.close()
                raise

    def __call__(self, rows: np.ndarray) -> None:
        if self.mcap is not None:
            self.mcap.write_rows(rows)
        first = (-self.n_in) % self.every          # the first row on the global thinning grid
        csv = rows[first::self.every]
        self.n_in += len(rows)
        np.savetxt(self._fh, csv[:, :len(CSV_COLUMNS)], delimiter=",", fmt="%.17g")
        first = (-self.n_csv) % self.summary_every
        keep = csv[first::self.summary_every]
        self.kept[self.n_kept:self.n_kept + len(keep)] = keep
        self.n_kept += len(keep)
        self.n_csv += len(csv)

    def finish(self, error: str = "") -> dict:
        """Close run.csv (and finish run.mcap); write summary.json and scenario.yaml; returns the
        summary."""
        self.close()
        extra = {"summary_rows_every": self.summary_every} if self.summary_every > 1 else {}
        return runfiles.write_summary(self.out, self.scen, self.kept[:self.n_kept], error,
                                      **extra)

    def close(self) -> None:
        """Close run.csv and finish run.mcap (complete, with the rows so far). Idempotent."""
        try:
            if not self._fh.closed:
                self._fh.close()
        finally:                # run.csv failing to close (a full disk) leaves run.mcap whole
            if self.mcap is not None:
                self.mcap.close()
