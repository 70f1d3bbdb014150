"""The heavy, independent work of ``ptl register`` and ``ptl stitch`` as tasks on a dask.distributed cluster.

``--workers N`` starts a ``LocalCluster`` of N worker processes on this machine; ``--scheduler tcp://HOST:8786``
uses a running cluster (``dask scheduler`` and ``dask worker``). dask is the optional extra
``pocket-timelapse[distributed]``; nothing here imports it until a cluster is asked for.

What runs where
---------------
Tasks (on the workers):

- SIFT extraction, a few images per task (:attr:`Distributed.images_per_task`), each into a scratch COLMAP
  database of the worker's own;
- matching and two-view verification, a chunk of pairs per task (:attr:`Distributed.pairs_per_task`), in a
  scratch database holding just the features those pairs need;
- stitching, one session per task.

The driver (the ``ptl`` process) alone writes ``colmap.db`` (SQLite has one writer), the Parquet tables and the
panorama files, so the project is what a one-process run makes: the same rows, written by the same code, with
COLMAP's own bytes for keypoints, descriptors, matches and geometries. The alignment graph, the reference
choice, the joint refinement, the time-lapse and splat training stay on the driver (they need everything at
once and are a small part of the time).

Data route
----------
Workers read the *photos* from the shared file system: the project folder (``PROJECT/colmap_images``, whose
links point at the photos) must be mounted at the same path on every worker, as a LocalCluster has it.
Everything that lives in ``colmap.db`` travels through the driver as bytes: an extraction task returns its
rows (cameras, images, rigs, frames, keypoints, descriptors); a matching task receives the rows of the
images of its pairs and returns the rows of ``matches`` and ``two_view_geometries``; a stitching task returns
the encoded panorama (JPEG or PNG) and its alpha mask. No worker opens the project's database, so nothing
depends on SQLite locking over a network file system. Bytes moved per photo: its features once out of
extraction (about 0.6 MB at 4096 SIFT features) and once into each matching chunk that holds one of its pairs
(2.2 MB per photo in all, measured by ``benchmarks/scale.py``).

Image ids: each extraction task is given its own range of COLMAP ids (one camera, rig, frame and image per
photo), so results merge in any order; ids differ from a one-process run's, which assigns them in thread
order anyway, and everything downstream maps images by name.

A worker that dies (killed, out of memory) loses its running tasks; the scheduler gives them to another
worker (up to dask's ``distributed.scheduler.allowed-failures``, 3 by default). Tasks only write their own
scratch files, so running one twice is harmless.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sqlite3
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

from .extras import install_hint
from .options import require

log = logging.getLogger(__name__)

# COLMAP's tables whose ids count up by themselves; an extraction task starts them at its own offset
_AUTOINCREMENT = ("cameras", "images", "rigs", "frames")
_MATCH_TABLES = ("matches", "two_view_geometries")
# ids no other table refers to, counted without AUTOINCREMENT: left out of a task's rows so the driver's
# database numbers them (photos with GPS get a pose prior each)
_RENUMBERED = {"pose_priors": "pose_prior_id"}


class DistributedUnavailable(ImportError):
    """dask.distributed is not installed: ``--workers`` and ``--scheduler`` need the extra."""


def require_dask():
    """Import and return ``dask.distributed``, or raise :class:`DistributedUnavailable` naming the extra."""
    try:
        import dask.distributed as dd
    except ImportError as exc:
        raise DistributedUnavailable(f"--workers/--scheduler need dask.distributed, which is not installed "
                                     f"({exc}): {install_hint('distributed')}") from exc
    return dd


@dataclass
class Distributed:
    """Where the tasks run: a local cluster of ``workers`` processes, or the running cluster at ``scheduler``.

    Parameters
    ----------
    workers : int, optional
        Start a ``LocalCluster`` of this many worker processes (one thread each) for the run.
    scheduler : str, optional
        Address of a running scheduler (``tcp://HOST:8786``); its workers must see the project folder at the
        same path (module docstring).
    images_per_task : int
        Photos per extraction task.
    pairs_per_task : int
        Image pairs per matching task.
    in_flight_per_worker : int
        Tasks handed out ahead per worker; bounds the driver's memory (results are merged as they come).
    """

    workers: int | None = None
    scheduler: str | None = None
    images_per_task: int = 8
    pairs_per_task: int = 200
    in_flight_per_worker: int = 2

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first option with a bad value."""
        require((self.workers is None) != (self.scheduler is None), self, "workers",
                "a count of workers or a scheduler address (one of the two)")
        if self.workers is not None:
            require(int(self.workers) >= 1, self, "workers", "a count >= 1")
        if self.scheduler is not None:
            require(isinstance(self.scheduler, str) and "://" in self.scheduler, self, "scheduler",
                    "an address like tcp://HOST:8786")
        require(self.images_per_task >= 1, self, "images_per_task", "a count >= 1")
        require(self.pairs_per_task >= 1, self, "pairs_per_task", "a count >= 1")
        require(self.in_flight_per_worker >= 1, self, "in_flight_per_worker", "a count >= 1")

    @contextlib.contextmanager
    def connect(self) -> Iterator[Pool]:
        """A :class:`Pool` on the cluster for the duration of the ``with`` block (a LocalCluster is closed)."""
        dd = require_dask()
        if not log.isEnabledFor(logging.DEBUG):  # dask's INFO lines (workers starting, closing) drown ptl's report
            for name in ("distributed", "distributed.nanny", "distributed.scheduler", "distributed.worker"):
                logging.getLogger(name).setLevel(logging.WARNING)
        cluster = None
        if self.workers is not None:
            # processes, not threads: COLMAP and NumPy release the GIL only in parts, and a killed process is
            # what the scheduler knows how to recover from
            cluster = dd.LocalCluster(n_workers=int(self.workers), threads_per_worker=1, processes=True,
                                      dashboard_address=None)
            address = cluster.scheduler_address
        else:
            address = self.scheduler
        try:
            try:
                client = dd.Client(address, timeout="30s")
            except OSError as exc:
                raise ConnectionError(f"cannot reach the dask scheduler at {address} ({exc}); start one with "
                                      "`dask scheduler` and workers with `dask worker ADDRESS`") from exc
            try:
                pool = Pool(client, self)
                if not pool.per_host:
                    client.wait_for_workers(1, timeout=60)
                    pool = Pool(client, self)
                yield pool
            finally:
                client.close()
        finally:
            if cluster is not None:
                cluster.close()


class Pool:
    """A connected client plus the bounded task loop used by extraction, matching and stitching."""

    def __init__(self, client, spec: Distributed) -> None:
        self.client = client
        self.spec = spec
        workers = client.scheduler_info(n_workers=-1)["workers"] if _takes_n_workers(client) else \
            client.scheduler_info()["workers"]
        # worker threads per host: a task gives COLMAP its host's cores divided among them
        self.per_host = dict(Counter(urlparse(addr).hostname for addr in workers for _ in
                                     range(int(workers[addr].get("nthreads", 1)))))
        self.n_workers = len(workers)
        self.tasks = 0
        self.bytes_moved = 0  # task inputs and results that went through the driver
        self.driver_seconds = 0.0  # the driver's own share: reading rows for tasks, writing results

    @property
    def window(self) -> int:
        return max(1, self.n_workers) * self.spec.in_flight_per_worker

    def imap(self, fn: Callable, arg_tuples: Iterable[tuple]) -> Iterator:
        """Run ``fn(*args)`` for each tuple on the cluster; yield results as they finish.

        At most :attr:`window` tasks are out at a time and the argument tuples are made lazily, so the driver
        holds only those tasks' inputs and one result at a time.
        """
        dd = require_dask()
        it = iter(arg_tuples)
        done = dd.as_completed()

        def submit_next() -> bool:
            try:
                args = next(it)
            except StopIteration:
                return False
            done.add(self.client.submit(fn, *args, pure=False))
            self.tasks += 1
            return True

        for _ in range(self.window):
            if not submit_next():
                break
        for fut in done:
            result = fut.result()  # re-raises the task's error (after the scheduler's retries of lost workers)
            fut.release()
            submit_next()
            yield result

    # -- registration ---------------------------------------------------------------------------------
    def extract(self, db_path: str | os.PathLike, image_dir: str | os.PathLike, names: Sequence[str],
                options) -> None:
        """Extract ``names`` on the workers and merge their rows into ``db_path`` (what
        :func:`ptl_core.registration.features.sift_extract` does in one process)."""
        names = list(names)
        if not names:
            return
        _ensure_schema(db_path)
        from .registration.database import database_images
        from .registration.features import sift_extract

        cut_short = set(names) & set(database_images(db_path))  # rows of a run cut short, without keypoints
        if cut_short:  # extracted here: a task's rows would collide with those image rows
            sift_extract(db_path, image_dir, sorted(cut_short), options)
            names = [n for n in names if n not in cut_short]
            if not names:
                return
        base = _max_id(db_path)
        k = _chunk_size(len(names), self.spec.images_per_task, self.n_workers)
        chunks = [names[i:i + k] for i in range(0, len(names), k)]
        args = ((str(Path(image_dir).resolve()), chunk, base + i * k, options, self.per_host)
                for i, chunk in enumerate(chunks))
        for rows in self.imap(_extract_task, args):
            self._merge(db_path, rows, replace=False)

    def match(self, db_path: str | os.PathLike, name_pairs: Sequence[tuple[str, str]], options) -> None:
        """Match and verify ``name_pairs`` on the workers and merge the results into ``db_path``."""
        pairs = list(name_pairs)
        if not pairs:
            return
        k = _chunk_size(len(pairs), self.spec.pairs_per_task, self.n_workers)

        def args():
            for i in range(0, len(pairs), k):
                chunk = pairs[i:i + k]
                names = sorted({n for p in chunk for n in p})
                t = time.perf_counter()
                rows = _feature_rows(db_path, names)
                self.driver_seconds += time.perf_counter() - t
                self.bytes_moved += _size(rows)
                yield rows, chunk, options, self.per_host

        for rows in self.imap(_match_task, args()):
            self._merge(db_path, rows, replace=True)

    def _merge(self, db_path, rows: dict, replace: bool) -> None:
        t = time.perf_counter()
        _insert(db_path, rows, replace=replace)
        self.driver_seconds += time.perf_counter() - t
        self.bytes_moved += _size(rows)


def _size(rows: dict) -> int:
    """Bytes of the blobs and texts in dumped rows (what dominates what a task sends or returns)."""
    return sum(len(v) for _, data in rows.values() for r in data for v in r if isinstance(v, (bytes, str)))


def _takes_n_workers(client) -> bool:
    import inspect

    return "n_workers" in inspect.signature(client.scheduler_info).parameters


def _chunk_size(n: int, most: int, workers: int) -> int:
    """Items per task: at most ``most``, and small enough that every worker gets about two tasks."""
    return max(1, min(most, math.ceil(n / max(1, 2 * workers))))


# -- SQLite rows ---------------------------------------------------------------------------------------
def _connect(db_path, readonly: bool = False) -> sqlite3.Connection:
    if readonly:
        return sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=30)
    return sqlite3.connect(str(db_path), timeout=30)


def _ensure_schema(db_path) -> None:
    """Make COLMAP's tables in ``db_path`` (pycolmap creates them on open)."""
    from .registration.database import load_pycolmap

    with load_pycolmap().Database.open(str(db_path)):
        pass


def _tables(con: sqlite3.Connection) -> list[str]:
    return [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table' AND "
                                      "name != 'sqlite_sequence' ORDER BY name")]


def _max_id(db_path) -> int:
    """The largest id used so far by any of COLMAP's counted tables (the next extraction starts above it)."""
    con = _connect(db_path)
    try:
        return max(int(con.execute(f"SELECT COALESCE(MAX(rowid), 0) FROM {t}").fetchone()[0])
                   for t in _AUTOINCREMENT)
    finally:
        con.close()


def _dump(db_path, tables: Sequence[str] | None = None) -> dict[str, tuple[list[str], list[tuple]]]:
    """Every row of ``tables`` (default: all of COLMAP's), as ``{table: (columns, rows)}``."""
    con = _connect(db_path, readonly=True)
    try:
        out = {}
        for t in tables or _tables(con):
            cur = con.execute(f"SELECT * FROM {t}")
            out[t] = ([d[0] for d in cur.description], cur.fetchall())
        return out
    finally:
        con.close()


def _insert(db_path, rows: dict[str, tuple[list[str], list[tuple]]], replace: bool) -> None:
    """Write dumped rows into ``db_path`` in one transaction."""
    verb = "INSERT OR REPLACE" if replace else "INSERT"
    con = _connect(db_path)
    try:
        with con:
            for t, (cols, data) in rows.items():
                if data:
                    con.executemany(f"{verb} INTO {t} ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
                                    data)
    finally:
        con.close()


def _feature_rows(db_path, names: Sequence[str]) -> dict[str, tuple[list[str], list[tuple]]]:
    """The rows a matching task needs for the images ``names``: images, their cameras, rigs and frames,
    keypoints and descriptors (same ids as in ``db_path``)."""
    con = _connect(db_path, readonly=True)
    try:
        marks = ", ".join("?" * len(names))
        ids = [r[0] for r in con.execute(f"SELECT image_id FROM images WHERE name IN ({marks})", list(names))]
        im = ", ".join("?" * len(ids))
        queries = {
            "images": (f"SELECT * FROM images WHERE image_id IN ({im})", ids),
            "cameras": (f"SELECT * FROM cameras WHERE camera_id IN (SELECT camera_id FROM images WHERE image_id "
                        f"IN ({im}))", ids),
            "frame_data": (f"SELECT * FROM frame_data WHERE sensor_type = 0 AND data_id IN ({im})", ids),
            "frames": (f"SELECT * FROM frames WHERE frame_id IN (SELECT frame_id FROM frame_data WHERE "
                       f"sensor_type = 0 AND data_id IN ({im}))", ids),
            "rigs": (f"SELECT * FROM rigs WHERE rig_id IN (SELECT rig_id FROM frames WHERE frame_id IN (SELECT "
                     f"frame_id FROM frame_data WHERE sensor_type = 0 AND data_id IN ({im})))", ids),
            "rig_sensors": (f"SELECT * FROM rig_sensors WHERE rig_id IN (SELECT rig_id FROM frames WHERE frame_id "
                            f"IN (SELECT frame_id FROM frame_data WHERE sensor_type = 0 AND data_id IN ({im})))",
                            ids),
            "keypoints": (f"SELECT * FROM keypoints WHERE image_id IN ({im})", ids),
            "descriptors": (f"SELECT * FROM descriptors WHERE image_id IN ({im})", ids),
        }
        present = set(_tables(con))
        out = {}
        for t in ("rigs", "cameras", "frames", "images", "frame_data", "rig_sensors", "keypoints", "descriptors"):
            if t not in present:  # an older COLMAP schema without rigs and frames
                continue
            sql, params = queries[t]
            cur = con.execute(sql, params)
            out[t] = ([d[0] for d in cur.description], cur.fetchall())
        return out
    finally:
        con.close()


# -- tasks (run on the workers) ------------------------------------------------------------------------
def _task_threads(requested: int, per_host: dict[str, int]) -> int:
    """COLMAP threads for this task: the option when set, else this host's cores shared by its workers."""
    if requested > 0:
        return int(requested)
    try:
        from dask.distributed import get_worker

        host = urlparse(get_worker().address).hostname
    except (ImportError, ValueError):
        host = None
    sharing = per_host.get(host, 1) if host else 1
    return max(1, (os.cpu_count() or 1) // max(1, sharing))


def _scratch() -> str | None:
    """The worker's own scratch folder (dask cleans it up), else the system's temporary folder."""
    try:
        from dask.distributed import get_worker

        return get_worker().local_directory
    except (ImportError, ValueError):
        return None


def _extract_task(image_dir: str, names: list[str], offset: int, options, per_host: dict[str, int]) -> dict:
    """SIFT of ``names`` into a scratch database whose ids start above ``offset``; returns its rows."""
    from .registration.features import sift_extract

    with tempfile.TemporaryDirectory(dir=_scratch(), prefix="ptl-extract-") as tmp:
        db = Path(tmp) / "chunk.db"
        _ensure_schema(db)
        con = _connect(db)
        try:
            with con:  # AUTOINCREMENT continues above the largest seq: this task's ids are offset+1 ..
                con.executemany("INSERT INTO sqlite_sequence (name, seq) VALUES (?, ?)",
                                [(t, int(offset)) for t in _AUTOINCREMENT])
        finally:
            con.close()
        sift_extract(db, image_dir, names, options, num_threads=_task_threads(options.num_threads, per_host))
        rows = _dump(db)
    for table, column in _RENUMBERED.items():
        if table in rows and column in rows[table][0]:
            cols, data = rows[table]
            k = cols.index(column)
            rows[table] = (cols[:k] + cols[k + 1:], [r[:k] + r[k + 1:] for r in data])
    ids = [r[0] for r in rows["images"][1]]
    if ids and not (offset < min(ids) and max(ids) <= offset + len(names)):
        raise RuntimeError(f"extraction task ids {min(ids)}..{max(ids)} outside its range {offset + 1}.."
                           f"{offset + len(names)} (a COLMAP version that numbers images differently?)")
    return rows


def _match_task(features: dict, pairs: list[tuple[str, str]], options, per_host: dict[str, int]) -> dict:
    """Match ``pairs`` against the given feature rows in a scratch database; returns the match rows."""
    from .registration.features import colmap_match

    with tempfile.TemporaryDirectory(dir=_scratch(), prefix="ptl-match-") as tmp:
        db = Path(tmp) / "chunk.db"
        _ensure_schema(db)
        _insert(db, features, replace=False)
        pairs_txt = Path(tmp) / "pairs.txt"
        pairs_txt.write_text("".join(f"{a} {b}\n" for a, b in pairs))
        colmap_match(db, pairs_txt, options, num_threads=_task_threads(options.num_threads, per_host))
        return _dump(db, _MATCH_TABLES)


def _stitch_task(stitcher, root: str, rows, canvas, session: int, digest: str) -> dict:
    """One session stitched on a worker: the encoded panorama and alpha, or the error, plus the report lines."""
    from .calibrate import CalibrationError
    from .images import ImageReadError
    from .project import Project
    from .stitch import StitchError, StitchReport, encode_alpha

    report = StitchReport(canvas)
    out = {"session": session, "digest": digest, "skipped": report.skipped_images, "notes": report.notes}
    try:
        pano, info = stitcher._stitch_rows(Project(root), rows, canvas, report)
    except (StitchError, ImageReadError, CalibrationError) as exc:
        out["error"] = str(exc)
        return out
    out.update(color=stitcher.output.encode(pano.to_srgb8()), alpha=encode_alpha(pano.alpha8()), info=info,
               n_used=len(pano.used))
    return out


# -- command line ---------------------------------------------------------------------------------------
def add_arguments(parser) -> None:
    """``--workers`` and ``--scheduler`` for ``ptl register``, ``ptl stitch`` and ``ptl run``."""
    g = parser.add_argument_group(f"cluster (dask.distributed; {install_hint('distributed')})")
    g.add_argument("--workers", type=int, default=None, metavar="N",
                   help="run extraction, matching and stitching on a local cluster of N worker processes")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run them on the dask cluster at ADDRESS (tcp://HOST:8786); its workers must see the "
                        "project folder and the photos at the same paths")


def from_args(args) -> Distributed | None:
    """The :class:`Distributed` the flags ask for (None without them); fails early, naming the extra, when
    dask.distributed is not installed."""
    workers, scheduler = getattr(args, "workers", None), getattr(args, "scheduler", None)
    if workers is None and scheduler is None:
        return None
    if workers is not None and scheduler is not None:
        raise ValueError("give --workers N or --scheduler ADDRESS, not both")
    if workers is not None and workers < 1:
        raise ValueError(f"--workers must be at least 1, not {workers}")
    require_dask()
    return Distributed(workers=workers, scheduler=scheduler)
