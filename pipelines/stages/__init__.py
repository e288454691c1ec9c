"""The data stages: quasistatic dataset, dynamic sequences, validation.

Each stage is a function the CLI, Make and tests call alike. A stage

1. builds (or loads) the scene model and the list of samples with their
   content keys (``pipelines.manifest``);
2. returns at once if the published file carries the content key of exactly
   these samples, its checksums verify and every sample file is present
   ("reused 48/48 samples, nothing to do" — no sample file is opened);
3. otherwise sends only the missing/stale samples to Dask as tasks (a wave of
   poses at a time, or chains of motion segments), each task storing every
   finished sample atomically (``pipelines.store``);
4. assembles the HDF5 file from the per-sample store and renames it into place.

It holds ``OUT/<scene>/.lock`` while it runs. Files: ``OUT/<scene>/quasistatic.h5``,
``OUT/<scene>/dynamics.h5`` (schema in ``pipelines.store``); per-sample stores
``OUT/<scene>/quasistatic/`` and ``OUT/<scene>/dynamics/`` with ``samples/``,
``failed/``, ``corrupt/``.

Modules: ``quasistatic`` (waves), ``assemble`` (its HDF5), ``dynamics``,
``validate``, ``training`` (the training poses), ``surface`` (the ``/surface``
group), ``common`` (reports, runners).
"""
from pipelines import poses  # noqa: F401 (tests draw the stages' poses through it)
from pipelines.stages.common import StageReport, ValidationReport  # noqa: F401
from pipelines.stages.dynamics import SEGMENT_FRAMES, dynamics, dynamics_motions  # noqa: F401
from pipelines.stages.quasistatic import chunk_size, dataset  # noqa: F401
from pipelines.stages.training import pose_filter, training_thetas  # noqa: F401
from pipelines.stages.validate import validate  # noqa: F401
