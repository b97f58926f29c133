"""Cohorts: many scans or skeletons (or randomised variants of one) into scenes, on Dask.

A *manifest* (CSV or TOML) lists inputs, each with optional per-case parameters; a row
may ask for K randomised variants of its anatomy (:mod:`recon.variants`), each
reproducible from its seed. Every case runs its stages, called by name,

``load`` -> ``variant`` -> ``reconstruct`` (volumes) -> ``mesh`` -> ``scene`` -> ``harness``

into ``DIR/<case>/``. The stages are the library's own (:mod:`vascsim.pipeline`): the scene is
assembled in memory and its harness run drives that same in-memory scene.

The engine is ``dask.distributed``: a ``LocalCluster`` on this machine by default
(``workers`` processes of one thread each, ``memory_limit`` each), or an existing
scheduler (``scheduler="tcp://host:8786"``), so the same call scales to a cluster. The
output folder must then be visible at the same path from every worker.

Reliability
-----------
* One failing case never stops the batch: its traceback goes to ``DIR/<case>/error.txt``,
  its one-line error to the summaries.
* Memory: each case runs under a data-segment limit (``RLIMIT_DATA``) sized so that the
  worker process stays within its memory limit, so a case needing more fails with a
  ``MemoryError`` record while the worker lives on (dask's own limit stays as a backstop).
  ``--memory-limit`` is the worker's limit; a manifest's ``memory_limit`` column lowers it
  for one case.
* Resumable: a case is built in a temporary folder beside ``DIR/<case>`` and moved into
  place whole; ``DIR/<case>/outputs.json`` (written last) lists every file with its size
  and SHA-256, the case parameters' hash and the input's fingerprint. A rerun skips a case
  only when all of that still matches (checked, not assumed), and redoes a half-written,
  corrupted, changed or failed one. ``force=True`` redoes everything.
* ``DIR/batch.json`` and ``DIR/batch.csv``: per case status (``ok`` or ``error``), what the run did (``ran``, ``skipped: complete``),
  wall and CPU seconds, peak memory (the resident peak of the process that ran the case,
  the worker's own few hundred MB included) and the quality figures (watertight, manifold,
  genus and whether it matches the graph's cycles, topology against a truth graph, proxy
  counts, lumen deviation, push check, harness result); rewritten as cases finish, so an
  interrupted batch leaves a summary too. ``DIR/<case>/status.json`` has the details per stage.

Manifest columns (CSV header, or keys of TOML ``[[case]]`` tables, with a ``[defaults]``
table for all rows); only ``input`` is required:

``case`` name (default: the input's stem; letters, digits, ``_``, ``-``) ·
``input`` path (relative to the manifest) · ``kind`` graph|volume (default from the
extension) · ``units`` of a .swc/.vtp · ``truth`` graph file to compare a reconstruction
with · ``config`` TOML file (or TOML inline table) with ``[enhance]``..``[radius]``
(:class:`recon.reconstruct.ReconstructParams`) and ``[mesh.sections]``/``[mesh.tiling]``
(:class:`recon.mesh.MeshParams`) and ``[scene]`` (:class:`scenes.build.SceneParams`) ·
``stages`` subset of reconstruct, mesh, scene, harness (space- or ``;``-separated in CSV) ·
``levels`` Catmull-Clark levels (2) · ``open_ends`` · ``picture`` (write PNGs; false) ·
``formats`` scene formats (mjcf,usd) · ``wire`` preset or none (0.035) · ``push_steps`` ·
``inlet`` node · ``harness_steps`` (1000) · ``harness_mode`` native|query · ``target`` ·
``memory_limit`` (e.g. 2GB) · variants: ``variants`` K, ``seed``, ``radius_scale``,
``stenosis`` (severity), ``stenosis_branch``, ``stenosis_position``,
``stenosis_length_mm``, ``angle_jitter_deg``, ``noise_sd`` (volumes); a range is
``low:high`` in CSV or ``[low, high]`` in TOML. Variant ``i`` of a row draws from
``SeedSequence([seed, i])``.

Example (CSV; the TOML form has the same keys)::

    case,input,levels,variants,seed,radius_scale,stenosis,angle_jitter_deg,truth
    willis,demo.json,2,100,1,0.85:1.15,0.2:0.6,5,
    p7,scans/p7.nii.gz,2,,,,,,scans/p7_truth.json

gives ``willis_v000`` .. ``willis_v099`` (variants of one anatomy) and ``p7`` (a scan,
reconstructed, its topology compared with the truth graph).
"""


from ._case import case_complete, run_case
from ._manifest import (DEFAULT_HARNESS_STEPS, PIPELINE_STAGES, STAGES, SUMMARY_COLUMNS, CaseSpec, parse_memory,
                        read_manifest)
from ._memory import _memory_cap  # noqa: F401 (tests)
from ._run import CLUSTER_CONFIG, local_cluster, run_batch

__all__ = ["CaseSpec", "STAGES", "PIPELINE_STAGES", "SUMMARY_COLUMNS", "read_manifest", "case_complete", "run_case",
           "run_batch", "local_cluster", "CLUSTER_CONFIG", "parse_memory", "DEFAULT_HARNESS_STEPS"]
