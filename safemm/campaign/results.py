"""Campaign results: one Parquet row per episode, streamed to disk as episodes finish.

A results folder holds::

    campaign.json        the campaign's name, key (hash of what decides the episodes), source
    spec.toml            the spec's text
    episodes.parquet     the table (one row per episode), rewritten by compact()
    parts/part-*.parquet rows written since the last compaction (each file written to a
                         temporary name and renamed, so a killed run loses no written row)
    recordings/          .rrd / .mcap of the re-run worst episodes

Reading merges the table and the parts; when an episode has several rows (an error row
re-run with ``--retry-errors``) the last written wins.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

__all__ = ["SCHEMA", "ResultStore", "FolderMismatchError"]

_F64, _I64, _STR, _BOOL = pa.float64(), pa.int64(), pa.string(), pa.bool_()

SCHEMA = pa.schema([
    pa.field("episode", _I64, nullable=False, metadata={"doc": "episode number"}),
    pa.field("campaign", _STR, metadata={"doc": "campaign name"}),
    pa.field("key", _STR, metadata={"doc": "campaign key (hash of the spec's draws)"}),
    pa.field("scenario", _STR), pa.field("plant", _STR), pa.field("system", _STR),
    pa.field("status", _STR, metadata={"doc": "'ok' or 'error'"}),
    pa.field("error", _STR, metadata={"doc": "error text of an error row"}),
    pa.field("attempts", _I64, metadata={"doc": "runs of the episode (a crashed worker's is retried)"}),
    pa.field("worker", _STR, metadata={"doc": "host:pid that ran the episode"}),
    pa.field("h", _F64, metadata={"unit": "s"}),
    pa.field("max_steps", _I64),
    pa.field("seed", _I64, metadata={"doc": "planner seed"}),
    pa.field("truth_kind", _STR), pa.field("truth_seed", _I64),
    pa.field("truth_abs_mean", _F64, metadata={"doc": "mean |w| of the truth over the GP domain"}),
    pa.field("truth_abs_max", _F64, metadata={"doc": "max |w| of the truth over the GP domain"}),
    pa.field("x0", pa.list_(_F64), metadata={"doc": "start state (state units)"}),
    pa.field("unsafe_shift", pa.list_(_F64), metadata={"doc": "shift of each unsafe box, (boxes * n) flattened"}),
    pa.field("n_observations", _I64),
    pa.field("observations", pa.list_(_F64), metadata={"doc": "drawn first observations, (count * q) flattened; empty: the base ones"}),
    pa.field("reached", _BOOL), pa.field("safe", _BOOL),
    pa.field("steps", _I64), pa.field("first_goal_step", _I64),
    pa.field("mode_goal", _I64), pa.field("mode_explore", _I64), pa.field("mode_fallback", _I64),
    pa.field("unsafe_entries", _I64),
    pa.field("containment_checked", _I64), pa.field("containment_violations", _I64),
    pa.field("band_violations", _I64, metadata={"doc": "null when the loop does not report it"}),
    pa.field("fallback_steps", _I64),
    pa.field("plan_median_s", _F64, metadata={"unit": "s"}),
    pa.field("plan_p95_s", _F64, metadata={"unit": "s"}),
    pa.field("plan_max_s", _F64, metadata={"unit": "s"}),
    pa.field("step_wall_median_s", _F64, metadata={"unit": "s"}),
    pa.field("step_wall_max_s", _F64, metadata={"unit": "s"}),
    pa.field("episode_wall_s", _F64, metadata={"unit": "s"}),
    pa.field("finished_at", _STR, metadata={"doc": "UTC, ISO 8601"}),
])
"""Columns of the results table (units in the field metadata)."""


class FolderMismatchError(ValueError):
    """A results folder that belongs to another campaign (a different key)."""


def _table(rows: list[dict]) -> pa.Table:
    cols = {f.name: [r.get(f.name) for r in rows] for f in SCHEMA}
    for name in ("x0", "unsafe_shift", "observations"):
        cols[name] = [[] if v is None else list(v) for v in cols[name]]
    return pa.Table.from_pydict(cols, schema=SCHEMA)


def _atomic_write(table: pa.Table, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    pq.write_table(table, tmp)
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)


class ResultStore:
    """The results folder of one campaign.

    Parameters
    ----------
    folder : str or Path
        Created when missing.
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.table_path = self.folder / "episodes.parquet"
        self.parts = self.folder / "parts"
        self.recordings = self.folder / "recordings"

    # -- metadata ---------------------------------------------------------------------
    def bind(self, spec) -> None:
        """Claim the folder for ``spec`` (write ``campaign.json`` and ``spec.toml``), or
        check that it already belongs to it.

        Raises
        ------
        FolderMismatchError
            If the folder holds results of a campaign with another key.
        """
        self.folder.mkdir(parents=True, exist_ok=True)
        meta_path = self.folder / "campaign.json"
        if meta_path.is_file():
            meta = json.loads(meta_path.read_text())
            if meta.get("key") != spec.key:
                raise FolderMismatchError(
                    f"{self.folder} holds campaign {meta.get('name')!r} with key {meta.get('key')}, "
                    f"not this spec's {spec.name!r} with key {spec.key} (the base scenario or "
                    "a randomization changed); use another --out"
                )
        from safemm.campaign.spec import spec_payload

        meta = {"name": spec.name, "key": spec.key, "source": spec.source,
                "episodes": spec.episodes, "scenario": spec.base.name, "plant": spec.base.plant,
                "system": spec.base.system, "h": spec.base.h, "payload": spec_payload(spec)}
        meta_path.write_text(json.dumps(meta, indent=2) + "\n")
        if spec.text:
            (self.folder / "spec.toml").write_text(spec.text)

    def meta(self) -> dict:
        """The folder's ``campaign.json`` (empty when absent)."""
        p = self.folder / "campaign.json"
        return json.loads(p.read_text()) if p.is_file() else {}

    # -- rows -------------------------------------------------------------------------
    def append(self, rows: list[dict]) -> Path | None:
        """Write ``rows`` as a new part file (atomically); None when ``rows`` is empty."""
        if not rows:
            return None
        self.parts.mkdir(parents=True, exist_ok=True)
        path = self.parts / f"part-{time.time_ns():020d}-{os.getpid()}.parquet"
        _atomic_write(_table(rows), path)
        return path

    def _files(self) -> list[Path]:
        files = [self.table_path] if self.table_path.is_file() else []
        if self.parts.is_dir():
            files += sorted(self.parts.glob("part-*.parquet"))
        return files

    def read(self) -> pa.Table:
        """Every episode's latest row, sorted by episode (an empty table when none)."""
        tables = [pq.read_table(f).cast(SCHEMA) for f in self._files()]
        if not tables:
            return SCHEMA.empty_table()
        t = pa.concat_tables(tables)
        order = {}
        for i, ep in enumerate(t.column("episode").to_pylist()):
            order[ep] = i  # the last written row wins
        keep = [order[ep] for ep in sorted(order)]
        return t.take(pa.array(keep, pa.int64()))

    def finished(self, include_errors: bool = True) -> set[int]:
        """Episodes that have a row (``include_errors=False``: an ``"ok"`` row)."""
        t = self.read()
        eps = t.column("episode").to_pylist()
        if include_errors:
            return set(eps)
        return {e for e, s in zip(eps, t.column("status").to_pylist()) if s == "ok"}

    def compact(self) -> int:
        """Rewrite the table with every part merged in and delete the parts; returns the
        number of rows."""
        files = self._files()
        if files == [self.table_path] or not files:
            return self.read().num_rows
        t = self.read()
        _atomic_write(t, self.table_path)
        for f in files:
            if f != self.table_path:
                f.unlink(missing_ok=True)
        return t.num_rows
