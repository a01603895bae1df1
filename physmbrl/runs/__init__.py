"""One run directory: what every training command (``train``, ``sac``) writes and every reader
(``sweep``, ``curves``, ``report``, ``analyze``, ``eval``, ``export``) reads::

    RUN_DIR/
      config.json     the run record (.record): method, system, URDF, seed, dtype, physmbrl
                      version, hyperparameters, command line
      metrics.csv     one row per episode, columns fixed by the first row (.metrics)
      tb/             TensorBoard event files, the same scalars (.metrics)
      checkpoint.pt   the latest checkpoint, replaced atomically (.checkpoint)
      system.urdf     a copy of the URDF the run was trained on; its sha256 is in config.json
                      and the checkpoint (.provenance)
      LOCK            present while a process writes the run, holding its PID; flock'ed for
                      the writer's life, removed on release (.directory)
      DONE            present once the run finished its budget

A sweep puts its runs at ``OUT/<system>/<method>/seed<k>/``; :func:`identify` names the run
of any directory (.identity).

Modules: ``directory`` (layout, lock, :class:`RunDir`, :func:`check_new_run_dir`), ``record``
(:class:`RunRecord`), ``identity`` (:func:`identify`), ``metrics`` (writer and
:func:`read_metrics_table`), ``checkpoint`` (:func:`read_checkpoint`), ``provenance``
(:func:`run_urdf`, :func:`sha256_text`).
"""

from .checkpoint import CHECKPOINT, read_checkpoint, write_checkpoint
from .directory import (CONFIG, DONE, LOCK, RUN_FILES, RunDir, RunInUseError, atomic_write_text,
                        check_new_run_dir)
from .identity import SET_ASIDE, RunId, identify, sweep_path
from .metrics import METRICS, MetricsError, MetricsTable, read_metrics_table, why_none_usable
from .provenance import URDF_COPY, has_run_urdf, run_urdf, sha256_text, urdf_provenance
from .record import RunRecord, read_run_record

__all__ = ["CHECKPOINT", "CONFIG", "DONE", "LOCK", "METRICS", "RUN_FILES", "SET_ASIDE", "URDF_COPY",
           "MetricsError", "MetricsTable", "RunDir", "RunId", "RunInUseError", "RunRecord",
           "atomic_write_text", "check_new_run_dir", "has_run_urdf", "identify", "read_checkpoint", "read_metrics_table",
           "read_run_record", "run_urdf", "sha256_text", "sweep_path", "urdf_provenance", "why_none_usable", "write_checkpoint"]
